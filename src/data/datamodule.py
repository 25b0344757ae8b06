"""The datamodule every world shares: generated splits, served as dicts of tensors.

A world subclasses `SequenceDataModule` and implements `generate(split, seed)`, returning a dict
of tensors with one row per sequence:

    frames      [N, T, C, H, W] float32 in [0, 1]   x_0 .. x_{T-1}
    actions     [N, T, A]       float32             a_t is executed after x_t and yields x_{t+1}
    cf_actions  [N, A]          (optional) another action in place of a_{T-2}
    cf_frames   [N, C, H, W]    (optional) the true x_{T-1} that cf_actions would have produced
    subset/NAME [N, T] bool     (optional) steps t that belong to a named subset (e.g. wraps)

Worlds that cannot compute counterfactual frames leave the cf_* keys out, and the harness skips
the counterfactual metrics instead of faking them.
"""

from __future__ import annotations

import hashlib

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from data import SettingError

SPLITS = ("train", "val", "test")


def split_seed(seed: int, split: str) -> int:
    """A seed for one split, disjoint from the other splits' seeds for any global seed."""
    return int(np.random.SeedSequence([seed, SPLITS.index(split)]).generate_state(1)[0])


def tensors_hash(tensors: dict[str, torch.Tensor]) -> str:
    """Content hash of a split: same bytes, same hash, whatever produced them."""
    digest = hashlib.sha256()
    for key in sorted(tensors):
        digest.update(key.encode())
        digest.update(tensors[key].contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


class DictDataset(Dataset):
    """Rows of a dict of equally long tensors."""

    def __init__(self, tensors: dict[str, torch.Tensor]):
        lengths = {len(value) for value in tensors.values()}
        if len(lengths) != 1:
            raise ValueError(f"tensors of different lengths: { {k: len(v) for k, v in tensors.items()} }")
        self.tensors = tensors
        self.length = lengths.pop()

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return {key: value[index] for key, value in self.tensors.items()}


class EpochShuffle(Sampler[int]):
    """A permutation drawn from (seed, epoch) alone: a run resumed at epoch e sees the batches an
    uninterrupted run would. Lightning calls `set_epoch` at the start of every epoch."""

    def __init__(self, length: int, seed: int):
        self.length, self.seed, self.epoch = length, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.length

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed + self.epoch)
        return iter(torch.randperm(self.length, generator=generator).tolist())


class SequenceDataModule(L.LightningDataModule):
    """Generates train/val/test once, from split seeds derived from `seed`, and serves them.

    Subclasses set `channels`, `height`, `width` and `action_dim` in their constructor and
    implement `generate`. `num_sequences` maps each split to its number of sequences.
    """

    channels: int
    action_dim: int

    def __init__(
        self,
        height: int,
        width: int,
        seq_len: int,
        batch_size: int,
        num_sequences: dict[str, int],
        seed: int = 0,
        loader_workers: int = 0,
    ):
        super().__init__()
        if seq_len < 2:
            raise SettingError(f"seq_len={seq_len} is too short: a sequence needs at least 2 frames (t = 0 is never scored)")
        if batch_size < 1:
            raise SettingError(f"batch_size={batch_size} is invalid: use 1 or more")
        if height < 1 or width < 1:
            raise SettingError(f"height={height}, width={width} is invalid: both must be positive")
        for split in SPLITS:
            if num_sequences.get(split, 0) < 1:
                raise SettingError(f"num_sequences.{split}={num_sequences.get(split)} is invalid: each split needs at least 1 sequence")
        if num_sequences["train"] < batch_size:
            raise SettingError(
                f"num_sequences.train={num_sequences['train']} is smaller than one batch "
                f"(batch_size={batch_size}): raise it or lower data.batch_size"
            )
        self.height, self.width, self.seq_len = height, width, seq_len
        self.batch_size = batch_size
        self.num_sequences = dict(num_sequences)
        self.seed = seed
        self.loader_workers = loader_workers
        self.splits: dict[str, dict[str, torch.Tensor]] = {}

    def generate(self, split: str, seed: int) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        for split in SPLITS:
            if split not in self.splits:
                self.splits[split] = self.generate(split, split_seed(self.seed, split))

    @property
    def data_hash(self) -> str:
        """Hash of every split's bytes: two runs with equal data_hash saw the same data."""
        self.setup()
        return tensors_hash({f"{split}/{key}": value for split in SPLITS for key, value in self.splits[split].items()})

    @property
    def subsets(self) -> tuple[str, ...]:
        """Names of the step subsets (`subset/NAME` keys) the test split marks."""
        self.setup()
        return tuple(key.split("/", 1)[1] for key in self.splits["test"] if key.startswith("subset/"))

    def example_sequences(self) -> dict[str, dict]:
        """Named sequences for figures: {name: {frames [T,C,H,W], actions [T,A], steps, labels}}.

        `steps` are the time indices to show and `labels` their captions. The default takes the
        first test sequence; worlds override it to show the paper's figures.
        """
        self.setup()
        test = self.splits["test"]
        steps = list(range(1, min(self.seq_len, 6)))
        return {"test0": {"frames": test["frames"][0], "actions": test["actions"][0], "steps": steps, "labels": [f"t={t}" for t in steps]}}

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        self.setup()
        dataset = DictDataset(self.splits[split])
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=EpochShuffle(len(dataset), split_seed(self.seed, split)) if shuffle else None,
            drop_last=shuffle,
            num_workers=self.loader_workers,
            persistent_workers=self.loader_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

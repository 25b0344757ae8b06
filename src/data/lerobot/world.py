"""A recorded LeRobotDataset v3.0 in a local folder as a world: `data=lerobot data.root=DIR`.

The camera's video is decoded once, resized to height x width (grey or RGB by `channels`), and
cached with the action column (data/cache.py: atomic, locked, keyed by the folder's content and the
decoding settings), so a second run starts in seconds. Splits are whole episodes; windows of
`seq_len` frames, `frame_stride` recorded frames apart, start every `stride` of them and never
cross an episode's end.

Time alignment (docs/contract.md): row t of a LeRobotDataset holds the observation at t and the action
commanded after it, so a_t yields x_{t+1} as in every world. With `frame_stride` k > 1 the step
from x_t to x_{t+k} was made by a_t .. a_{t+k-1}, which the window's action concatenates (k * A
values). Recorded data has no counterfactual futures: no cf_* keys, so no cf metrics.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from data import SettingError, cache
from data.datamodule import SPLITS, SequenceDataModule
from data.episodes import positive_int, source_hash
from data.lerobot.format import DEFAULT_FEATURES, check_frames, decode_camera, open_recording, read_frames_table, vectors

log = logging.getLogger(__name__)


def dataset_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith("."))


def folder_hash(root: Path) -> str:
    """Hash of the dataset's files (names and bytes): a changed or re-recorded dataset misses old caches."""
    digest = hashlib.sha256()
    for path in dataset_files(root):
        digest.update(str(path.relative_to(root)).encode())
        with path.open("rb") as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
    return digest.hexdigest()[:16]


def fingerprint(root: Path) -> str:
    """What identifies the dataset's files without reading them: each one's name, size and
    modification time (in ns), as make and rsync judge a file changed."""
    digest = hashlib.sha256()
    for path in dataset_files(root):
        stat = path.stat()
        digest.update(f"{path.relative_to(root)}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


def content_hash(root: Path, cache_dir: str) -> str:
    """folder_hash of the dataset, computed once per fingerprint of its files and kept beside the
    cache (cache_dir/lerobot-content-FINGERPRINT.json): every later run and sweep job reads the
    files' sizes and times, not their bytes (a 2 GB recording: 2-6 s of hashing per process). A
    touched but unchanged file hashes again once, to the same content and so the same cache."""
    note = Path(cache_dir) / f"lerobot-content-{fingerprint(root)}.json"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return json.loads(note.read_text())["content"]
    content = folder_hash(root)
    with contextlib.suppress(OSError):  # a cache folder that cannot be written: hash again next time
        note.parent.mkdir(parents=True, exist_ok=True)
        cache.write_atomic(note, json.dumps({"root": str(root.resolve()), "content": content}).encode())
    return content


def episode_ranges(text: str, count: int) -> list[int]:
    """Episodes of a LeRobot `splits` entry ("0:96" or "0:10,20:30")."""
    chosen = []
    for part in str(text).split(","):
        start, _, stop = part.partition(":")
        chosen += range(int(start), min(int(stop), count))
    return chosen


class LeRobotDataModule(SequenceDataModule):
    """Windows of a LeRobotDataset's episodes; settings in conf/data/lerobot.yaml."""

    def __init__(
        self,
        root: str,
        camera: str | None = None,
        action_key: str = "action",
        action_norm: str = "mean_std",
        height: int = 32,
        width: int = 32,
        channels: int = 3,
        seq_len: int = 10,
        frame_stride: int = 1,
        stride: int = 5,
        batch_size: int = 8,
        split: str = "auto",
        split_fractions: Mapping[str, float] | None = None,
        cache_dir: str = ".cache/bench",
        seed: int = 0,
        loader_workers: int = 0,
    ):
        if root is None:
            raise SettingError("root is not set: give the folder of a LeRobotDataset, e.g. data.root=~/datasets/my_robot")
        self.recording = open_recording(root)
        features, cameras = self.recording.info["features"], self.recording.cameras
        if camera is None and len(cameras) != 1:
            raise SettingError(f"camera is not set and the dataset has {len(cameras)} cameras: set data.camera to one of {', '.join(cameras) or '(none)'}")
        camera = camera if camera is not None else cameras[0]
        if camera not in cameras:
            raise SettingError(f"camera={camera!r} is not a camera of this dataset: use one of {', '.join(cameras) or '(none: it has no videos)'}")
        feature = features.get(action_key)
        float_features = ", ".join(k for k, f in features.items() if f.get("dtype") in ("float32", "float64") and k not in DEFAULT_FEATURES)
        if feature is None:
            raise SettingError(f"action_key={action_key!r} is not a feature of this dataset: use one of {float_features}")
        if action_key in DEFAULT_FEATURES:  # the format's own bookkeeping (the clock, the indices), which every dataset has
            raise SettingError(f"action_key={action_key!r} is the dataset's own bookkeeping, not an action: use one of {float_features}")
        if feature.get("dtype") not in ("float32", "float64") or len(feature.get("shape", [])) != 1:
            raise SettingError(f"action_key={action_key!r} is a {feature.get('dtype')} of shape {feature.get('shape')}, not a vector: name a float feature of shape [n]")
        if action_norm not in ("mean_std", "none"):
            raise SettingError(f"action_norm={action_norm!r} is invalid: use mean_std (the training episodes' mean and std) or none")
        if channels not in (1, 3):
            raise SettingError(f"channels={channels} is invalid: use 1 (grey) or 3 (RGB)")
        if split not in ("auto", "seeded"):
            raise SettingError(f"split={split!r} is invalid: use auto (the dataset's own train/val/test splits if it has all three, else seeded) or seeded")
        self.frame_stride, self.stride = positive_int("frame_stride", frame_stride), positive_int("stride", stride)
        self.camera, self.action_key, self.action_norm, self.channels = camera, action_key, action_norm, channels
        self.action_dim = int(feature["shape"][0]) * self.frame_stride
        self.cache_dir = cache_dir
        self.split_episodes = self._splits(split, dict(split_fractions or {"train": 0.8, "val": 0.1, "test": 0.1}), seed)
        lengths = self.recording.episodes.set_index("episode_index")["length"]
        span = (seq_len - 1) * frame_stride + 1  # recorded frames a window covers
        short = lengths[lengths < span]
        if len(short):
            raise SettingError(
                f"seq_len={seq_len} is longer than {len(short)} of the {len(lengths)} episodes (a window of frames {frame_stride} "
                f"apart covers {span} recorded frames; the shortest episode has {int(lengths.min())}): lower data.seq_len or data.frame_stride"
            )
        self.windows_per_split = {s: int(sum((lengths[e] - span) // (stride * frame_stride) + 1 for e in self.split_episodes[s])) for s in SPLITS}
        if self.windows_per_split["train"] < batch_size:
            raise SettingError(
                f"batch_size={batch_size} is more than the {self.windows_per_split['train']} training windows of "
                f"{len(self.split_episodes['train'])} episodes: lower data.batch_size or data.stride"
            )
        super().__init__(height=height, width=width, seq_len=seq_len, batch_size=batch_size, num_sequences=self.windows_per_split, seed=seed, loader_workers=loader_workers)
        self.decoded: dict[str, torch.Tensor] | None = None

    def _splits(self, split: str, fractions: dict[str, float], seed: int) -> dict[str, list[int]]:
        """Episode indices per split: the dataset's own if `split` is auto and it names all three,
        else a seeded permutation cut by `fractions` (each split at least one episode)."""
        indices = self.recording.episodes["episode_index"].to_numpy()
        own = self.recording.info.get("splits") or {}
        if split == "auto" and set(SPLITS) <= set(own):
            self.split_source = "the dataset's own (meta/info.json splits)"
            return {s: episode_ranges(own[s], int(indices.max()) + 1) for s in SPLITS}
        if set(fractions) != set(SPLITS) or not all(value > 0 for value in fractions.values()):
            raise SettingError(f"split_fractions={fractions} is invalid: give a positive share for each of {', '.join(SPLITS)}")
        if len(indices) < 3:
            raise SettingError(f"root={str(self.recording.root)!r} has {len(indices)} episodes: splitting by episode needs at least 3 (one per split)")
        order = np.random.default_rng(seed).permutation(indices)
        total = sum(fractions.values())
        counts = {s: max(1, round(len(order) * fractions[s] / total)) for s in ("val", "test")}
        counts["train"] = len(order) - counts["val"] - counts["test"]
        self.split_source = f"seeded by episode (seed {seed}, fractions {fractions})"
        bounds = np.cumsum([0] + [counts[s] for s in SPLITS])
        return {s: sorted(int(e) for e in order[bounds[i] : bounds[i + 1]]) for i, s in enumerate(SPLITS)}

    @functools.cached_property
    def content_hash(self) -> str:
        return content_hash(self.recording.root, self.cache_dir)

    def cache_settings(self) -> dict:
        return {
            "world": "lerobot", "content": self.content_hash, "source": source_hash([Path(__file__).with_name("format.py")]),
            "camera": self.camera, "action_key": self.action_key, "height": self.height, "width": self.width, "channels": self.channels,
        }  # fmt: skip

    def _decode(self) -> dict[str, torch.Tensor]:
        """Every recorded frame (uint8, resized), its action (normalised by `action_norm`) and its
        episode, the frames and raw actions from the cache or decoded once."""
        if self.decoded is None:
            settings = self.cache_settings()
            name = f"lerobot-{cache.settings_key(settings)}"
            with cache.locked(self.cache_dir, name):
                tensors = cache.load(self.cache_dir, name, settings)
                if tensors is None:
                    cache.ensure_writable(self.cache_dir)
                    started = time.perf_counter()
                    table = read_frames_table(self.recording, [self.action_key])
                    check_frames(self.recording, table)
                    tensors = {
                        "frames": decode_camera(self.recording, table, self.camera, self.height, self.width, self.channels),
                        "actions": torch.tensor(vectors(table[self.action_key])),
                        "episode_index": torch.tensor(table.episode_index.to_numpy(np.int64)),
                    }
                    info = {"decode_s": round(time.perf_counter() - started, 2)}
                    cache.save(self.cache_dir, name, tensors, settings, info)
                    log.info("lerobot %s: decoded %d frames in %.1f s, cached as %s/%s.pt", self.recording.root, len(table), info["decode_s"], self.cache_dir, name)
                else:
                    log.info("lerobot %s: loaded %s/%s.pt", self.recording.root, self.cache_dir, name)
            train = torch.isin(tensors["episode_index"], torch.tensor(self.split_episodes["train"]))
            mean, std = self.action_scale(tensors["actions"][train])
            self.decoded = tensors | {"actions": (tensors["actions"] - mean) / std}
        return self.decoded

    def action_scale(self, train_actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and std that normalise the action: the training episodes' (not meta/stats.json's,
        which count the test split too: the test split is read once, for the final numbers)."""
        if self.action_norm == "none":
            return torch.zeros(train_actions.shape[1]), torch.ones(train_actions.shape[1])
        mean, std = train_actions.mean(0), train_actions.std(0)
        return mean, torch.where(std > 0, std, torch.ones_like(std))

    def generate(self, split: str, seed: int) -> dict[str, torch.Tensor]:
        decoded = self._decode()
        actions = decoded["actions"]
        k, span = self.frame_stride, (self.seq_len - 1) * self.frame_stride + 1
        frames, moves = [], []
        for episode in self.split_episodes[split]:
            rows = torch.nonzero(decoded["episode_index"] == episode).squeeze(1)
            starts = torch.arange(0, len(rows) - span + 1, self.stride * k)
            index = rows[starts[:, None] + torch.arange(self.seq_len) * k]  # [W, T] rows x_t
            frames.append(decoded["frames"][index])
            # a_t of the window: the k recorded actions from x_t to x_{t+k} (past the episode's end: zeros, never scored)
            steps = starts[:, None, None] + torch.arange(self.seq_len)[None, :, None] * k + torch.arange(k)
            padded = torch.cat([actions[rows], torch.zeros(k, actions.shape[1])])
            moves.append(padded[steps.clamp(max=len(rows))].flatten(2))
        return {"frames": torch.cat(frames).float() / 255, "actions": torch.cat(moves)}

    @property
    def source(self) -> dict:
        """The dataset's identity, for the run's MLflow dataset inputs."""
        return {
            "uri": str(self.recording.root.resolve()), "repo_id": self.recording.info.get("repo_id", self.recording.root.name),
            "fps": self.recording.fps, "episodes": len(self.recording.episodes), "content_hash": self.content_hash,
            "camera": self.camera, "splits": self.split_source,
        }  # fmt: skip

    def deviations(self) -> list[str]:
        shape = self.recording.info["features"][self.camera]["shape"]
        return [
            f"recorded data ({self.recording.root.name}): no counterfactual futures, so no cf metrics; camera {self.camera}"
            + (f" resized from {shape[0]} x {shape[1]} to {self.height} x {self.width}" if list(shape[:2]) != [self.height, self.width] else "")
            + (" made grey" if self.channels == 1 else "")
            + f"; actions {'normalised by the training episodes (mean, std)' if self.action_norm == 'mean_std' else 'as recorded'}"
            + (f", {self.frame_stride} recorded actions per step" if self.frame_stride > 1 else "")
        ]

"""The minimal world: one pixel, moved by the action, wrapping at the borders."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from data.datamodule import SPLITS
from data.minimal import MinimalDataModule


def world(**overrides):
    settings = dict(height=8, width=12, seq_len=10, batch_size=8, num_sequences={"train": 16, "val": 8, "test": 32}, seed=0)
    settings.update(overrides)
    module = MinimalDataModule(**settings)
    module.setup()
    return module


def positions(frames: torch.Tensor) -> np.ndarray:
    """(row, col) of the single lit pixel of every frame [..., 1, H, W]."""
    flat = frames.flatten(-3).argmax(-1).numpy()
    return np.stack([flat // frames.shape[-1], flat % frames.shape[-1]], axis=-1)


@pytest.mark.parametrize("actions", ["right_down", "four"])
def test_each_action_moves_the_pixel_one_step_with_wrap(actions):
    module = world(actions=actions)
    test = module.splits["test"]
    assert torch.all(test["frames"].flatten(2).sum(-1) == 1)  # exactly one lit pixel, value 1.0
    pos = positions(test["frames"])
    moves = np.array([(0, 1), (1, 0), (0, -1), (-1, 0)])[: module.action_dim]
    step = moves[test["actions"].argmax(-1).numpy()[:, :-1]]  # a_t moves x_t to x_{t+1}
    expected = (pos[:, :-1] + step) % [8, 12]
    assert np.array_equal(pos[:, 1:], expected)
    wrapped = np.any(pos[:, :-1] + step != expected, axis=-1)
    assert np.array_equal(test["subset/wrap"][:, 1:].numpy(), wrapped)
    assert wrapped.any() and not test["subset/wrap"][:, 0].any()


def test_counterfactual_frame_follows_the_other_action():
    module = world()
    test = module.splits["test"]
    assert torch.all((test["cf_actions"] != test["actions"][:, -2]).any(-1))
    before = positions(test["frames"][:, -2])
    moves = np.array([(0, 1), (1, 0)])[test["cf_actions"].argmax(-1).numpy()]
    assert np.array_equal(positions(test["cf_frames"]), (before + moves) % [8, 12])


def test_policies():
    constant = world(policy="constant").splits["test"]["actions"]
    assert torch.all(constant == constant[:, :1])
    sticky = world(policy="sticky", switch_prob=0.0).splits["test"]["actions"]
    assert torch.all(sticky == sticky[:, :1])
    random = world(policy="random").splits["test"]["actions"].argmax(-1).float()
    assert 0.4 < random.mean() < 0.6  # both actions, i.i.d.


def sequences(data: dict[str, torch.Tensor]) -> list[bytes]:
    """Each sequence's frames and actions together, as bytes: one entry per row."""
    return [f.numpy().tobytes() + a.numpy().tobytes() for f, a in zip(data["frames"], data["actions"])]


def shared(left: dict[str, torch.Tensor], right: dict[str, torch.Tensor]) -> float:
    """Fraction of `left`'s sequences (frames and actions together) that also occur in `right`."""
    others = set(sequences(right))
    return float(np.mean([row in others for row in sequences(left)]))


def test_seeded_and_splits_disjoint():
    even = {"train": 64, "val": 64, "test": 64}  # equal sizes: splits drawn from one seed would be copies
    first, again, other = world(num_sequences=even), world(num_sequences=even), world(num_sequences=even, seed=1)
    for split in SPLITS:  # the same seed gives every split again, every key and row bit for bit
        assert first.splits[split].keys() == again.splits[split].keys()
        for key in first.splits[split]:
            assert torch.equal(first.splits[split][key], again.splits[split][key]), (split, key)
    assert first.data_hash == again.data_hash != other.data_hash
    assert world().data_hash == world().data_hash != world(seed=1).data_hash
    # By chance a sequence (one of 8 * 12 starts times 2**10 action rows, a_{T-1} included) is among
    # 64 others with probability 64 / 98304 < 0.1%; a split drawn from another's seed shares 100%.
    for left in SPLITS:
        for right in SPLITS:
            if left != right:
                assert shared(first.splits[left], first.splits[right]) < 0.05, (left, right)
            assert shared(other.splits[left], first.splits[right]) < 0.05, ("seed 1", left, "seed 0", right)


def test_example_sequences_pass_through_the_centre():
    examples = world().example_sequences()
    for name in ("right", "down"):
        example = examples[name]
        assert tuple(positions(example["frames"][3])) == (4, 6)
        assert example["steps"] == [2, 3, 4]


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"seq_len": 1}, "seq_len=1"),
        ({"batch_size": 0}, "batch_size=0"),
        ({"policy": "greedy"}, "policy='greedy'"),
        ({"num_sequences": {"train": 4, "val": 8, "test": 8}}, "smaller than one batch"),
    ],
)
def test_bad_settings(overrides, message):
    with pytest.raises(ValueError, match=message):
        world(**overrides)

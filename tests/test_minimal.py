"""The minimal world: one pixel, moved by the action, wrapping at the borders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from data import SettingError
from data.datamodule import SPLITS
from data.minimal import POLICIES, SHARES, MinimalDataModule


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


def starts(data: dict[str, torch.Tensor]) -> np.ndarray:
    """Each sequence's start cell as one index, row * width + col."""
    return data["frames"][:, 0].flatten(1).argmax(-1).numpy()


def sequences(data: dict[str, torch.Tensor]) -> set[bytes]:
    """The distinct sequences of a split: start cell and the actions a_0..a_{T-2} that make its frames
    (a_{T-1} makes none), read from the frames and actions themselves."""
    actions = data["actions"].argmax(-1).numpy()[:, :-1]
    return {np.concatenate([[start], row]).tobytes() for start, row in zip(starts(data), actions)}


def counterfactual_sequences(data: dict[str, torch.Tensor]) -> set[bytes]:
    """The sequences the counterfactuals ask about: a_{T-2} replaced by cf_actions."""
    actions = data["actions"].argmax(-1).numpy()[:, :-1]
    actions[:, -1] = data["cf_actions"].argmax(-1).numpy()
    return {np.concatenate([[start], row]).tobytes() for start, row in zip(starts(data), actions)}


def default_world(seed: int, **overrides) -> MinimalDataModule:
    """The world at conf/data/minimal.yaml's settings (sizes included)."""
    conf = yaml.safe_load((Path(__file__).parents[1] / "conf" / "data" / "minimal.yaml").read_text())
    settings = {key: value for key, value in conf.items() if key not in ("_target_", "seed")}
    return world(**{**settings, "seed": seed, **overrides})


def test_seeded():
    first, again, other = world(), world(), world(seed=1)
    for split in SPLITS:  # the same seed gives every split again, every key and row bit for bit
        assert first.splits[split].keys() == again.splits[split].keys()
        for key in first.splits[split]:
            assert torch.equal(first.splits[split][key], again.splits[split][key]), (split, key)
    assert first.data_hash == again.data_hash != other.data_hash


@pytest.mark.parametrize("policy", POLICIES)
@pytest.mark.parametrize("seed", range(5))
def test_splits_share_no_sequence_at_the_default_sizes(seed, policy):
    # Drawn independently, 13-23 of the 512 test sequences and 5-13 of the 256 validation ones were
    # copies of a training sequence (seeds 0-4, random policy; with `constant` all of them).
    module = default_world(seed, policy=policy)
    assert {split: len(module.splits[split]["frames"]) for split in SPLITS} == module.num_sequences
    seen = {split: sequences(module.splits[split]) for split in SPLITS}
    asked = {split: counterfactual_sequences(module.splits[split]) for split in SPLITS}
    for left in SPLITS:
        for right in SPLITS:
            if left != right:
                assert not seen[left] & seen[right], (left, right, len(seen[left] & seen[right]))
                assert not asked[left] & seen[right], ("counterfactuals of", left, right, len(asked[left] & seen[right]))


def test_each_split_keeps_to_its_share_of_sequence_space():
    module = default_world(0)
    for split in SPLITS:
        data = module.splits[split]
        start = np.stack(np.divmod(starts(data), module.width), axis=1)
        low, high = SHARES[split]
        u = module.sequence_u(start, data["actions"].argmax(-1).numpy())
        assert ((low <= u) & (u < high)).all(), split
    # The shares are of sequence space: over uniformly drawn sequences u is uniform, and another
    # seed partitions it anew.
    rng = np.random.default_rng(0)
    start, actions = np.stack([rng.integers(8, size=100_000), rng.integers(12, size=100_000)], axis=1), rng.integers(2, size=(100_000, 10))
    u = module.sequence_u(start, actions)
    assert np.allclose([np.mean(u < 0.8), np.mean((0.8 <= u) & (u < 0.9))], [0.8, 0.1], atol=0.005)
    assert np.mean((u < 0.8) == (default_world(1).sequence_u(start, actions) < 0.8)) < 0.7


def test_the_other_splits_sizes_leave_a_split_as_it_is():
    small, large = world(num_sequences={"train": 16, "val": 8, "test": 8}), world(num_sequences={"train": 16, "val": 64, "test": 512})
    for key in small.splits["train"]:
        assert torch.equal(small.splits["train"][key], large.splits["train"][key]), key


def test_a_world_too_small_to_split_says_so():
    with pytest.raises(SettingError, match=r"num_sequences\.\w+=\d+: only 0 of \d+ .* this world has 2 distinct sequences .*policy=constant"):
        world(height=1, width=1, seq_len=2, policy="constant")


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

"""The minimal world: one pixel, moved by the action, wrapping at the borders."""

from __future__ import annotations

import numpy as np
import pytest
import torch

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


def test_seeded_and_splits_disjoint():
    first, again, other = world(), world(), world(seed=1)
    assert torch.equal(first.splits["test"]["frames"], again.splits["test"]["frames"])
    assert first.data_hash == again.data_hash != other.data_hash
    assert not torch.equal(first.splits["train"]["actions"][:16], first.splits["test"]["actions"][:16])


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

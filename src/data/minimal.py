"""The paper's minimal world (Sec. IV-A): one bright pixel on a dark field, moved by the action.

Frames are `height` x `width`, one grey channel; the object is 1.0 on 0.0. Each action is one-hot:
`right_down` (the paper's two neurons: [1, 0] right, [0, 1] down) or `four` (right, down, left,
up). The object wraps around the borders. Policies:
- `random`: an i.i.d. action each step, so the next frame is knowable only from the action;
- `sticky`: keep the previous action, switch to a random one with probability `switch_prob`;
- `constant`: one action per sequence (the paper's figures).

The splits share no sequence, whatever their sizes. A sequence is its start cell and the actions
a_0..a_{T-2} that make its frames (a_{T-1} makes no frame in the window). A seeded hash of the
start cell and a_0..a_{T-3}, the sequence without its last scored action, maps it to u in [0, 1)
(`sequence_u`), and u partitions sequence space into fixed shares (`SHARES`): train u < 0.8, val
0.8 <= u < 0.9, test u >= 0.9. Each split draws candidates from its own split seed and keeps those
in its part until it has `num_sequences[split]` (copies within a split are allowed), so the parts do
not depend on the split sizes: a larger test split leaves the training data as it is. Leaving
a_{T-2} out of the hash puts a sequence and its counterfactual (the same with another a_{T-2}) in one
part, so no split's counterfactual sequence is another split's sequence either. The counterfactual
actions are drawn after the selection, from the split's generator.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from data import SettingError
from data.control import ActionSpace, ControlEpisode
from data.datamodule import SPLITS, SequenceDataModule, split_seed

MOVES = {  # action index -> (d_row, d_col)
    "right_down": [(0, 1), (1, 0)],
    "four": [(0, 1), (1, 0), (0, -1), (-1, 0)],
}
MOVE_NAMES = ("right", "down", "left", "up")  # of MOVES' entries, in their order
POLICIES = ("random", "sticky", "constant")
SHARES = {"train": (0.0, 0.8), "val": (0.8, 0.9), "test": (0.9, 1.0)}  # each split's part of sequence space: lo <= u < hi
MAX_CANDIDATES = 1000  # a split gives up (SettingError) after 1000 x num_sequences / its share candidates: its part is (nearly) empty

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))


def _mix(h: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser: a bijection of uint64 that scatters every input bit over the output."""
    h = (h ^ (h >> np.uint64(30))) * _MIX[0]
    h = (h ^ (h >> np.uint64(27))) * _MIX[1]
    return h ^ (h >> np.uint64(31))


class MinimalDataModule(SequenceDataModule):
    channels = 1

    def __init__(self, policy: str = "random", actions: str = "right_down", switch_prob: float = 0.1, **kwargs):
        if policy not in POLICIES:
            raise SettingError(f"policy={policy!r} is unknown: use one of {', '.join(POLICIES)}")
        if actions not in MOVES:
            raise SettingError(f"actions={actions!r} is unknown: use one of {', '.join(MOVES)}")
        if not 0.0 <= switch_prob <= 1.0:
            raise SettingError(f"switch_prob={switch_prob} is invalid: use a probability in [0, 1]")
        super().__init__(**kwargs)
        self.policy, self.actions_name, self.switch_prob = policy, actions, switch_prob
        self.moves = np.array(MOVES[actions])
        self.action_dim = len(self.moves)

    def _action_indices(self, rng: np.random.Generator, count: int) -> np.ndarray:
        shape = (count, self.seq_len)
        if self.policy == "random":
            return rng.integers(self.action_dim, size=shape)
        if self.policy == "constant":
            return np.repeat(rng.integers(self.action_dim, size=(count, 1)), self.seq_len, axis=1)
        indices = rng.integers(self.action_dim, size=shape)
        keep = rng.random(shape) >= self.switch_prob
        for t in range(1, self.seq_len):
            indices[:, t] = np.where(keep[:, t], indices[:, t - 1], indices[:, t])
        return indices

    def render(self, rows: np.ndarray, cols: np.ndarray) -> torch.Tensor:
        """Frames [..., 1, H, W] with the object at (rows, cols)."""
        frames = np.zeros(rows.shape + (1, self.height, self.width), dtype=np.float32)
        index = np.indices(rows.shape)
        frames[(*index, 0, rows, cols)] = 1.0
        return torch.from_numpy(frames)

    def rollout(self, start: np.ndarray, action_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions [N, T] (rows, cols) from start [N, 2] under actions [N, T], and wrap flags."""
        steps = self.moves[action_indices[:, :-1]]  # a_t moves x_t to x_{t+1}
        raw = start[:, None, :] + np.concatenate([np.zeros_like(steps[:, :1]), np.cumsum(steps, axis=1)], axis=1)
        size = np.array([self.height, self.width])
        positions = raw % size
        wrapped = np.zeros(action_indices.shape, dtype=bool)
        wrapped[:, 1:] = np.any(np.diff(positions, axis=1) != steps, axis=-1)
        return positions[..., 0], positions[..., 1], wrapped

    def one_hot(self, action_indices: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.eye(self.action_dim, dtype=np.float32)[action_indices])

    def sequence_u(self, start: np.ndarray, action_indices: np.ndarray) -> np.ndarray:
        """Each sequence's place u in [0, 1) in sequence space, [N]: a hash of the world's seed, the
        start cell (start [N, 2]) and a_0..a_{T-3} (action_indices [N, T]), the same for every split."""
        key = np.random.SeedSequence([self.seed, len(SPLITS)]).generate_state(1, np.uint64)[0]  # no split seed's stream
        h = np.full(len(start), key, dtype=np.uint64)
        for column in (start[:, 0], start[:, 1], *action_indices[:, : self.seq_len - 2].T):
            h = _mix((h ^ column.astype(np.uint64)) + _GOLDEN)
        return (h >> np.uint64(11)).astype(np.float64) * 2.0**-53

    def _select(self, split: str, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`count` sequences from `split`'s part of sequence space: start [count, 2], actions [count, T]."""
        low, high = SHARES[split]
        starts, actions, kept, drawn = [], [], 0, 0
        while kept < count:
            if drawn > MAX_CANDIDATES * count / (high - low):
                distinct = self.height * self.width * self.action_dim ** (1 if self._constant else self.seq_len - 1)
                raise SettingError(
                    f"num_sequences.{split}={count}: only {kept} of {drawn} sequences drawn fall in the {split} split's "
                    f"part of sequence space ({low} <= u < {high}); this world has {distinct} distinct sequences "
                    f"(height={self.height} x width={self.width} starts, action_dim={self.action_dim}, seq_len={self.seq_len}, "
                    f"policy={self.policy}), too few to split: raise height, width or seq_len"
                )
            batch = int(1.2 * (count - kept) / (high - low)) + 16
            start = np.stack([rng.integers(self.height, size=batch), rng.integers(self.width, size=batch)], axis=1)
            indices = self._action_indices(rng, batch)
            u = self.sequence_u(start, indices)
            inside = (low <= u) & (u < high)
            starts.append(start[inside])
            actions.append(indices[inside])
            kept, drawn = kept + int(inside.sum()), drawn + batch
        return np.concatenate(starts)[:count], np.concatenate(actions)[:count]

    @property
    def _constant(self) -> bool:
        """Whether every sequence keeps its first action (then a sequence is its start and a_0)."""
        return self.policy == "constant" or (self.policy == "sticky" and self.switch_prob == 0)

    def generate(self, split: str, seed: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng(seed)
        count = self.num_sequences[split]
        start, action_indices = self._select(split, rng, count)
        rows, cols, wrapped = self.rollout(start, action_indices)
        # Counterfactual: another action in place of a_{T-2}, and the x_{T-1} it would produce.
        shift = rng.integers(1, self.action_dim, size=count)
        cf_indices = (action_indices[:, -2] + shift) % self.action_dim
        cf_rows = (rows[:, -2] + self.moves[cf_indices, 0]) % self.height
        cf_cols = (cols[:, -2] + self.moves[cf_indices, 1]) % self.width
        return {
            "frames": self.render(rows, cols),
            "actions": self.one_hot(action_indices),
            "cf_actions": self.one_hot(cf_indices),
            "cf_frames": self.render(cf_rows, cf_cols),
            "subset/wrap": torch.from_numpy(wrapped),
        }

    @property
    def action_space(self) -> ActionSpace:
        return ActionSpace("discrete", self.action_dim, MOVE_NAMES[: self.action_dim])

    distance_unit = "cells"  # control: Manhattan distance on the wrapping grid

    def control_episodes(self, count: int, context: int, horizon: int, seed: int, split: str = "test") -> Iterator[ControlEpisode]:
        """`count` sequences of the `split` part of sequence space (drawn from `seed`), cut after
        `context` frames; the goal is the object where the sequence's own actions put it `horizon`
        steps later, and success is reaching its cell (tolerance 0 cells)."""
        length = context + horizon
        rng = np.random.default_rng([split_seed(self.seed, split), seed])
        start, indices = self._select(split, rng, count)
        indices = np.concatenate([indices, self._action_indices(rng, count)], axis=1)[:, :length]  # episodes longer than seq_len
        rows, cols, _ = self.rollout(start, indices)
        frames, actions = self.render(rows, cols), self.one_hot(indices)
        for i in range(count):
            goal = (rows[i, length - 1], cols[i, length - 1])
            simulator = MinimalSimulator(self, (rows[i, context - 1], cols[i, context - 1]), goal)
            yield ControlEpisode(simulator, frames[i, :context], actions[i, : context - 1], frames[i, length - 1], 0.0)

    def example_sequences(self) -> dict[str, dict]:
        """The paper's Fig. 2-5: a right-moving and a down-moving object through the centre."""
        centre = np.array([self.height // 2, self.width // 2])  # [4, 6] at 8 x 12
        through = min(3, self.seq_len - 1)  # the frame at the centre
        examples = {}
        for name, action in (("right", 0), ("down", 1)):
            start = (centre - through * self.moves[action]) % [self.height, self.width]
            indices = np.full((1, self.seq_len), action)
            rows, cols, _ = self.rollout(start[None], indices)
            steps = [t for t in (through - 1, through, through + 1) if 1 <= t < self.seq_len]
            examples[name] = {
                "frames": self.render(rows, cols)[0],
                "actions": self.one_hot(indices)[0],
                "steps": steps,
                "labels": [f"t={t}" for t in steps],
            }
        return examples


class MinimalSimulator:
    """The minimal world as a simulator (data/control.py): the object's cell, moved by one-hot actions."""

    def __init__(self, world: MinimalDataModule, cell: tuple[int, int], goal: tuple[int, int]):
        self.world, self.cell, self.goal = world, (int(cell[0]), int(cell[1])), goal

    def act(self, action: torch.Tensor) -> None:
        d_row, d_col = self.world.moves[int(action.argmax())]
        self.cell = ((self.cell[0] + d_row) % self.world.height, (self.cell[1] + d_col) % self.world.width)

    def observe(self) -> torch.Tensor:
        return self.world.render(np.array(self.cell[0]), np.array(self.cell[1]))

    def save(self) -> tuple[int, int]:
        return self.cell

    def restore(self, saved: tuple[int, int]) -> None:
        self.cell = saved

    def close(self) -> None:
        pass  # nothing held

    def distance(self) -> float:
        """Cells between the object and the goal's cell, across the wrapping borders (Manhattan)."""
        gaps = [(self.goal[0] - self.cell[0]) % self.world.height, (self.goal[1] - self.cell[1]) % self.world.width]
        return float(min(gaps[0], self.world.height - gaps[0]) + min(gaps[1], self.world.width - gaps[1]))

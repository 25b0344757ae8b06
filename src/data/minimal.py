"""The paper's minimal world (Sec. IV-A): one bright pixel on a dark field, moved by the action.

Frames are `height` x `width`, one grey channel; the object is 1.0 on 0.0. Each action is one-hot:
`right_down` (the paper's two neurons: [1, 0] right, [0, 1] down) or `four` (right, down, left,
up). The object wraps around the borders. Policies:
- `random`: an i.i.d. action each step, so the next frame is knowable only from the action;
- `sticky`: keep the previous action, switch to a random one with probability `switch_prob`;
- `constant`: one action per sequence (the paper's figures).
"""

from __future__ import annotations

import numpy as np
import torch

from data.datamodule import SequenceDataModule

MOVES = {  # action index -> (d_row, d_col)
    "right_down": [(0, 1), (1, 0)],
    "four": [(0, 1), (1, 0), (0, -1), (-1, 0)],
}
POLICIES = ("random", "sticky", "constant")


class MinimalDataModule(SequenceDataModule):
    channels = 1

    def __init__(self, policy: str = "random", actions: str = "right_down", switch_prob: float = 0.1, **kwargs):
        if policy not in POLICIES:
            raise ValueError(f"policy={policy!r} is unknown: use one of {', '.join(POLICIES)}")
        if actions not in MOVES:
            raise ValueError(f"actions={actions!r} is unknown: use one of {', '.join(MOVES)}")
        if not 0.0 <= switch_prob <= 1.0:
            raise ValueError(f"switch_prob={switch_prob} is invalid: use a probability in [0, 1]")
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

    def generate(self, split: str, seed: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng(seed)
        count = self.num_sequences[split]
        start = np.stack([rng.integers(self.height, size=count), rng.integers(self.width, size=count)], axis=1)
        action_indices = self._action_indices(rng, count)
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

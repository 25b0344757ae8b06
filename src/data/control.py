"""What a world gives control with a model in the loop (bench.control): episodes to act in.

A world that can be controlled has `control_episodes(count, context, horizon, seed, split)`,
yielding `ControlEpisode`s drawn from its held-out `split` ("val" to choose a plan, "test" for the
final numbers), each built when it is asked for, so that a caller can close one before the next
(a PyBullet episode holds a client of its own): the first `context` frames of an episode and the actions between them, a live
`Simulator` standing where the last of them was taken, and a goal: the frame the episode's own
actions reach `horizon` steps later, so every goal is reachable in `horizon` steps. A planner has
`horizon` steps to bring the simulator within `tolerance` of it.

A `Simulator` acts, renders and measures, and can save and restore its state, so the same planner
can use the true world as its model (the oracle): `save()` then `restore()` must replay exactly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from data import SettingError


class Simulator(Protocol):
    def act(self, action: torch.Tensor) -> None:
        """One control step under `action` [A] (the world's action encoding)."""

    def observe(self) -> torch.Tensor:
        """The frame now, [C, H, W] in [0, 1]."""

    def save(self) -> object: ...

    def restore(self, saved: object) -> None: ...

    def distance(self) -> float:
        """How far the world's state is from the episode's goal, in the world's own unit (`unit`)."""

    def close(self) -> None:
        """Free what it holds (a PyBullet world's client); it is not used after."""


@dataclass
class ActionSpace:
    """`discrete`: one-hot vectors of `dim` actions (named by `names`); `box`: vectors in [-1, 1]^dim."""

    kind: str
    dim: int
    names: tuple[str, ...] = ()

    def describe(self, action: torch.Tensor) -> str:
        if self.kind == "discrete" and self.names:
            return self.names[int(action.argmax())]
        return ",".join(f"{value:.2f}" for value in action.tolist())

    def sample(self, generator: np.random.Generator, shape: tuple[int, ...]) -> torch.Tensor:
        """Uniformly random actions, [*shape, dim]."""
        if self.kind == "discrete":
            return torch.from_numpy(np.eye(self.dim, dtype=np.float32)[generator.integers(self.dim, size=shape)])
        return torch.from_numpy(generator.uniform(-1.0, 1.0, size=(*shape, self.dim)).astype(np.float32))


@dataclass
class ControlEpisode:
    simulator: Simulator
    frames: torch.Tensor  # [context, C, H, W]: x_0 .. x_{c-1}, the last one is the simulator's now
    actions: torch.Tensor  # [context - 1, A]: a_0 .. a_{c-2}
    goal: torch.Tensor  # [C, H, W]: the frame `horizon` steps after the context's last
    tolerance: float  # success: simulator.distance() <= tolerance
    redrawn: int = 0  # draws left out before this one: no goal to act for (push: no push; line tracer: solved at the start)


def drawn(count: int, draw: Callable[[int], ControlEpisode | None], none: str) -> Iterator[ControlEpisode]:
    """`count` episodes from draw(0), draw(1), ...: a draw that gives None (no goal worth acting for)
    is left out and counted in the next episode's `redrawn`. After 20 * count draws, SettingError
    with the message `none` (what was not found and the fix)."""
    found, index, skipped = 0, 0, 0
    while found < count:
        if index >= 20 * count:
            raise SettingError(f"{none} ({index} draws)")
        episode = draw(index)
        index += 1
        if episode is None:
            skipped += 1
            continue
        found += 1
        yield dataclasses.replace(episode, redrawn=skipped)
        skipped = 0

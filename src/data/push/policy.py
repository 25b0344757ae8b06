"""The push world's pushing policy and one recorded episode under it (the world: data/push/__init__.py)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from data.push.scene import MAX_STEP, MOVED, PUSHER_RADIUS, REACH, TRAY, Simulator, Thing, displacement, pixels, place

# Policy (commands in action units)
APPROACH_SPEED = 1.0
PUSH_SPEED = (0.5, 1.0)
PUSH_STEPS = (4, 12)
BEHIND = 0.02  # m between the pusher and the object at the spot where a push starts
APPROACH_STEPS = 25  # give up a spot not reached in this many steps
FREE_MOVES = 0.3  # of the policy's choices are a move to a random point, not a push


class Pusher:
    """The pushing policy: to a spot behind an object, then through it toward a point of the tray;
    now and then (FREE_MOVES of the choices) to a random point instead, as a robot repositions.

    Commands are the direction to the goal at APPROACH_SPEED (slower when within one step of it)
    or the push direction at a speed drawn per push, plus AR(1) noise n_t = rho n_{t-1} +
    sqrt(1 - rho^2) sigma e_t, clipped to [-1, 1] per axis.
    """

    def __init__(self, things: Sequence[Thing], noise_std: float, noise_corr: float, switch_prob: float, rng: np.random.Generator):
        self.radii = [thing.radius for thing in things]
        self.noise_std, self.noise_corr, self.switch_prob, self.rng = noise_std, noise_corr, switch_prob, rng
        self.noise = rng.normal(0.0, noise_std, 2)
        self.done = True

    def _spot(self, positions: np.ndarray) -> np.ndarray:
        """Where the current move goes before pushing: the free point, or behind the target as seen
        along the push direction."""
        if self.free is not None:
            return self.free
        return positions[self.target] - self.direction * (self.radii[self.target] + PUSHER_RADIUS + BEHIND)

    def _choose(self, positions: np.ndarray) -> None:
        """A free point, or a target and push direction (toward a random point of the tray) whose
        spot the tip can reach; after 8 tries (objects against the rim) the last, its spot kept inside."""
        self.done, self.pushing, self.steps = False, False, 0
        self.push_steps, self.speed = int(self.rng.integers(*PUSH_STEPS)), float(self.rng.uniform(*PUSH_SPEED))
        self.free = self.rng.uniform(-REACH, REACH, 2) if self.rng.random() < FREE_MOVES else None
        for _ in range(8 if self.free is None else 0):
            self.target = int(self.rng.integers(len(positions)))
            away = self.rng.uniform(-0.6 * TRAY, 0.6 * TRAY, 2) - positions[self.target]
            angle = np.arctan2(away[1], away[0]) if np.linalg.norm(away) > 0.03 else self.rng.uniform(0, 2 * np.pi)
            self.direction = np.array([np.cos(angle), np.sin(angle)])
            if np.abs(self._spot(positions)).max() <= REACH:
                break

    def __call__(self, tip: np.ndarray, positions: np.ndarray) -> np.ndarray:
        if self.done or self.rng.random() < self.switch_prob:
            self._choose(positions)
        self.steps += 1
        if not self.pushing and self.steps > APPROACH_STEPS:  # blocked on the way
            self._choose(positions)
        if not self.pushing:
            offset = (np.clip(self._spot(positions), -REACH, REACH) - tip) / MAX_STEP
            distance = np.linalg.norm(offset)
            command = offset / max(distance, 1.0) * APPROACH_SPEED
            if distance < 0.5:  # there: push, or choose again after a free move
                self.pushing, self.done, self.steps = self.free is None, self.free is not None, 0
        if self.pushing:
            command = self.direction * self.speed
            self.done = self.steps >= self.push_steps
        fresh = self.rng.normal(0.0, self.noise_std * np.sqrt(1 - self.noise_corr**2), 2)
        self.noise = self.noise_corr * self.noise + fresh
        return np.clip(command + self.noise, -1.0, 1.0)


def counterfactual(action: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """`action` turned by +-`angle` degrees (random side), clipped to [-1, 1]."""
    turn = np.radians(angle) * rng.choice([-1.0, 1.0])
    rotation = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    return np.clip(rotation @ action, -1.0, 1.0)


@dataclass(frozen=True)
class EpisodeSettings:
    """What an episode's data depends on, besides its seed."""

    height: int
    width: int
    supersample: int
    length: int  # frames
    probes: tuple[int, ...]  # steps t at which to record a counterfactual x_{t+1}
    objects: int
    noise_std: float
    noise_corr: float
    switch_prob: float
    cf_angle: float


def run_episode(settings: EpisodeSettings, seed: Sequence[int]) -> dict[str, np.ndarray]:
    """Push for one episode: frames [L, 3, H, W], actions [L, 2], subset/contact [L] (the step that
    made x_t touched an object; never x_0), subset/moved [L] (that step moved an object in view by
    more than MOVED; never x_0), tip [L, 2] (the end effector in pixels: column, row),
    cf_actions [P, 2], cf_frames [P, 3, H, W]. Separate random streams for the scene, the policy and
    the counterfactuals keep the factual episode independent of where the probes are taken."""
    scene_rng, policy_rng, cf_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(list(seed)).spawn(3))
    things, positions, yaws, tip = place(settings.objects, scene_rng)
    policy = Pusher(things, settings.noise_std, settings.noise_corr, settings.switch_prob, policy_rng)
    length, shape = settings.length, (3, settings.height, settings.width)
    episode = {
        "frames": np.zeros((length, *shape), np.float32), "actions": np.zeros((length, 2), np.float32),
        "subset/contact": np.zeros(length, bool), "subset/moved": np.zeros(length, bool), "tip": np.zeros((length, 2), np.float32),
        "cf_actions": np.zeros((len(settings.probes), 2), np.float32), "cf_frames": np.zeros((len(settings.probes), *shape), np.float32),
    }  # fmt: skip
    probe_index = {step: i for i, step in enumerate(settings.probes)}
    with Simulator(settings.height, settings.width, settings.supersample) as sim:
        sim.reset(things, positions, yaws, tip)
        for t in range(length):
            episode["frames"][t] = sim.render()
            episode["tip"][t] = pixels(sim.tip(), settings.height, settings.width)
            episode["actions"][t] = policy(sim.tip(), sim.positions())
            if t in probe_index:
                i = probe_index[t]
                episode["cf_actions"][i] = counterfactual(episode["actions"][t], settings.cf_angle, cf_rng)
                episode["cf_frames"][i] = sim.probe(episode["cf_actions"][i])
            before = sim.positions()
            touched = sim.step(episode["actions"][t])
            if t + 1 < length:
                episode["subset/contact"][t + 1] = touched
                episode["subset/moved"][t + 1] = displacement(before, sim.positions()) > MOVED
    return episode


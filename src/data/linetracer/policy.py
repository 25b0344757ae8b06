"""The line tracer's driver and one recorded episode under it (the world: data/linetracer/__init__.py)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from data.linetracer.scene import Simulator, Track

# Controller (commands in action units)
CRUISE = 0.4  # both wheels on a straight line
GAIN = 0.8  # turn per unit of line position (-1 = under the left sensor, +1 = under the right)
SEARCH = 0.3  # turn toward the side where the line was last seen, once no sensor sees it
SETTLE_STEPS = 10  # steps driven before recording, so that the robot rests on its wheels


class Driver:
    """A proportional line follower on three sensors, plus AR(1) noise on the wheel commands.

    The line's position under the sensors is the readings' centroid, -1 (left) .. +1 (right);
    the turn is GAIN times that position. With no reading the robot turns by SEARCH toward the
    side where it last saw the line. The noise n_t = rho n_{t-1} + sqrt(1 - rho^2) sigma e_t
    (e_t standard normal, one per wheel) has standard deviation sigma = `noise_std` at every
    step and correlation rho = `noise_corr` between steps: the fresh part makes each action
    partly unpredictable from the past, the correlated part makes the turns vary.
    """

    def __init__(self, noise_std: float, noise_corr: float, rng: np.random.Generator):
        self.noise_std, self.noise_corr, self.rng = noise_std, noise_corr, rng
        self.noise = rng.normal(0.0, noise_std, 2)
        self.last_side = 1.0

    def __call__(self, readings: np.ndarray) -> np.ndarray:
        if readings.sum() > 0:
            position = float(np.dot(readings, [-1.0, 0.0, 1.0]) / readings.sum())
            turn = GAIN * position
            if position != 0:
                self.last_side = np.sign(position)
        else:
            turn = SEARCH * self.last_side
        fresh = self.rng.normal(0.0, self.noise_std * np.sqrt(1 - self.noise_corr**2), 2)
        self.noise = self.noise_corr * self.noise + fresh
        return np.clip(np.array([CRUISE + turn, CRUISE - turn]) + self.noise, -1.0, 1.0)


def counterfactual(action: np.ndarray, shift: float, rng: np.random.Generator) -> np.ndarray:
    """`action` turned harder to a random side: (left - s shift, right + s shift), s = +-1, clipped."""
    side = rng.choice([-1.0, 1.0])
    return np.clip(action + side * shift * np.array([-1.0, 1.0]), -1.0, 1.0)


# ---------------------------------------------------------------------------------------------
# Episodes


@dataclass(frozen=True)
class EpisodeSettings:
    """What an episode's data depends on, besides its seed."""

    height: int
    width: int
    supersample: int
    length: int  # frames
    probes: tuple[int, ...]  # steps t at which to record a counterfactual x_{t+1}
    noise_std: float
    noise_corr: float
    cf_shift: float
    tracks: tuple[str, ...]


def run_episode(settings: EpisodeSettings, seed: Sequence[int]) -> dict[str, np.ndarray]:
    """Drive one episode: frames [L, 1, H, W], actions [L, 2], cf_actions [P, 2], cf_frames [P, 1, H, W].

    Separate random streams for the track, the noise and the counterfactuals keep the factual
    episode independent of where the counterfactual probes are taken.
    """
    track_rng, noise_rng, cf_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(list(seed)).spawn(3))
    track = Track.random(settings.tracks[track_rng.integers(len(settings.tracks))], track_rng)
    start = track_rng.integers(len(track.points))
    direction = track_rng.choice([-1, 1])  # either way round
    tangent = track.points[(start + direction) % len(track.points)] - track.points[start]
    yaw = np.arctan2(tangent[1], tangent[0]) + track_rng.normal(0.0, 0.05)
    driver = Driver(settings.noise_std, settings.noise_corr, noise_rng)
    frames = np.zeros((settings.length, 1, settings.height, settings.width), np.float32)
    actions = np.zeros((settings.length, 2), np.float32)
    cf_actions = np.zeros((len(settings.probes), 2), np.float32)
    cf_frames = np.zeros((len(settings.probes), 1, settings.height, settings.width), np.float32)
    probe_index = {step: i for i, step in enumerate(settings.probes)}
    with Simulator(settings.height, settings.width, settings.supersample) as sim:
        sim.reset(track, *track.points[start], yaw)
        for _ in range(SETTLE_STEPS):
            sim.step(driver(sim.sensors()))
        for t in range(settings.length):
            frames[t, 0] = sim.render()
            actions[t] = driver(sim.sensors())
            if t in probe_index:
                i = probe_index[t]
                cf_actions[i] = counterfactual(actions[t], settings.cf_shift, cf_rng)
                cf_frames[i, 0] = sim.probe(cf_actions[i])
            sim.step(actions[t])
    return {"frames": frames, "actions": actions, "cf_actions": cf_actions, "cf_frames": cf_frames}


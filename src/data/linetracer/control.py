"""The line tracer as episodes to act in (data/control.py, bench.control): drive to a pose.

An episode is one of the world's test episodes (its seed's track, start and driver noise), driven
by its line follower to a step drawn from the episode's seed; the goal is the frame the follower's
next `horizon` commands reach. Success is the axle within TOLERANCE (cm) of where the follower
left it and the heading within YAW_TOLERANCE degrees (an error of 1 degree shifts the camera's
view, 0.10 m ahead, by 0.17 cm). Distances are the position error in cm, the heading error in
degrees divided by YAW_TOLERANCE / TOLERANCE counted the same. Each episode keeps its own PyBullet
client; saveState/restoreState replay exactly.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pybullet
import torch

from data.control import ControlEpisode
from data.episodes import BulletSimulator, cut
from data.linetracer.policy import SETTLE_STEPS, Driver, EpisodeSettings
from data.linetracer.scene import Simulator, Track

TOLERANCE = 0.5  # cm
YAW_TOLERANCE = 3.0  # degrees


class LineTracerSimulator(BulletSimulator):
    def __init__(self, sim: Simulator, goal: np.ndarray):
        super().__init__(sim)
        self.goal = goal  # x, y (m), yaw (rad)

    def observe(self) -> torch.Tensor:
        return torch.from_numpy(self.sim.render())[None]

    def distance(self) -> float:
        """cm: the larger of the position error and the heading error scaled so that YAW_TOLERANCE counts as TOLERANCE."""
        x, y, yaw = self.sim.pose()
        position = 100.0 * float(np.hypot(x - self.goal[0], y - self.goal[1]))
        heading = abs(np.degrees(np.angle(np.exp(1j * (yaw - self.goal[2])))))
        return max(position, float(heading) * TOLERANCE / YAW_TOLERANCE)


def control_episode(settings: EpisodeSettings, seed: Sequence[int], context: int, horizon: int) -> ControlEpisode | None:
    """Episode `seed` (as run_episode starts it) driven to a step s drawn from its seed in
    [context - 1, length - horizon), the simulator left at x_s; None where x_s is already within
    TOLERANCE of the goal (the follower barely moved in `horizon` steps: success without acting)."""
    track_rng, noise_rng, _ = (np.random.default_rng(s) for s in np.random.SeedSequence(list(seed)).spawn(3))  # as run_episode
    track = Track.random(settings.tracks[track_rng.integers(len(settings.tracks))], track_rng)
    start = track_rng.integers(len(track.points))
    direction = track_rng.choice([-1, 1])
    tangent = track.points[(start + direction) % len(track.points)] - track.points[start]
    yaw = np.arctan2(tangent[1], tangent[0]) + track_rng.normal(0.0, 0.05)
    driver = Driver(settings.noise_std, settings.noise_corr, noise_rng)
    found = int(np.random.default_rng(list(seed)).integers(context - 1, settings.length - horizon))
    sim = Simulator(settings.height, settings.width, settings.supersample)
    sim.reset(track, *track.points[start], yaw)
    for _ in range(SETTLE_STEPS):
        sim.step(driver(sim.sensors()))
    recording = {"states": [], "frames": [], "actions": [], "poses": []}
    for _ in range(found + horizon + 1):
        recording["states"].append(pybullet.saveState(physicsClientId=sim.client))
        recording["frames"].append(sim.render()[None])
        recording["poses"].append(np.array(sim.pose()))
        recording["actions"].append(driver(sim.sensors()))
        sim.step(recording["actions"][-1])
    window, past, goal = cut(sim.client, recording, found, context, horizon)
    simulator = LineTracerSimulator(sim, recording["poses"][found + horizon])
    if simulator.distance() <= TOLERANCE:
        simulator.close()
        return None
    return ControlEpisode(simulator, window, past, goal, TOLERANCE)

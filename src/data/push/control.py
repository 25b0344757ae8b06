"""The push world as episodes to act in (data/control.py, bench.control): reach a pushed scene.

An episode is one of the world's test episodes (the same seeds, so the same scenes and policy),
played by its pushing policy up to a moment when the next `horizon` steps push an object by more
than GOAL_PUSH; the goal is the frame those steps reach. Success is every object within
TOLERANCE of where the policy left it and the tip within TOLERANCE of where it ended: a planner
must push, not only move the arm. Distances are in cm. Each episode keeps its own PyBullet
client; saveState/restoreState replay exactly (deterministicOverlappingPairs, as for the probes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pybullet
import torch

from data.control import ControlEpisode
from data.episodes import BulletSimulator, cut
from data.push.policy import EpisodeSettings, Pusher
from data.push.scene import Simulator, place

GOAL_PUSH = 0.02  # m: an episode's goal moves some object by more than this
TOLERANCE = 1.0  # cm


class PushSimulator(BulletSimulator):
    def __init__(self, sim: Simulator, goal_positions: np.ndarray, goal_tip: np.ndarray):
        super().__init__(sim)
        self.goal_positions, self.goal_tip = goal_positions, goal_tip

    def observe(self) -> torch.Tensor:
        return torch.from_numpy(self.sim.render())

    def distance(self) -> float:
        """cm: the largest distance of the tip or an object from its goal position."""
        objects = np.linalg.norm(self.sim.positions() - self.goal_positions, axis=1).max()
        return 100.0 * float(max(objects, np.linalg.norm(self.sim.tip() - self.goal_tip)))


def control_episode(settings: EpisodeSettings, seed: Sequence[int], context: int, horizon: int) -> ControlEpisode | None:
    """Episode `seed` played by its policy to the first step s >= context - 1 whose next `horizon`
    steps push an object by GOAL_PUSH, the simulator left at x_s; None if no such step."""
    scene_rng, policy_rng, _ = (np.random.default_rng(s) for s in np.random.SeedSequence(list(seed)).spawn(3))  # as run_episode
    things, positions, yaws, tip = place(settings.objects, scene_rng)
    policy = Pusher(things, settings.noise_std, settings.noise_corr, settings.switch_prob, policy_rng)
    sim = Simulator(settings.height, settings.width, settings.supersample)
    sim.reset(things, positions, yaws, tip)
    recording = {"states": [], "frames": [], "actions": [], "objects": [], "tips": []}
    for _ in range(settings.length):
        recording["states"].append(pybullet.saveState(physicsClientId=sim.client))
        recording["frames"].append(sim.render())
        recording["objects"].append(sim.positions())
        recording["tips"].append(sim.tip())
        recording["actions"].append(policy(sim.tip(), sim.positions()))
        sim.step(recording["actions"][-1])
    objects = recording["objects"]
    found = next((s for s in range(context - 1, settings.length - horizon)
                  if np.linalg.norm(objects[s + horizon] - objects[s], axis=1).max() > GOAL_PUSH), None)  # fmt: skip
    if found is None:
        pybullet.disconnect(sim.client)
        return None
    window, past, goal = cut(sim.client, recording, found, context, horizon)
    return ControlEpisode(PushSimulator(sim, objects[found + horizon], recording["tips"][found + horizon]), window, past, goal, TOLERANCE)

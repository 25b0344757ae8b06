"""A robot arm pushing objects on a table, seen in colour from above: the action decides what moves.

The world of Finn et al. 2016's push data and BAIR robot pushing, built in PyBullet (DIRECT mode,
TinyRenderer, headless) since nothing here can download those data sets. A tray (a square table
with a low rim, 0.38 m inside) holds `objects` objects of different colours, shapes (box,
cylinder, long box) and masses, placed by the episode's seed. A two-link arm (assets/pusharm.urdf)
stands beside the tray; both its joints turn about z, and its vertical pusher reaches down to
TIP_HEIGHT above the table, so the end effector moves in the table plane at a fixed height, and
only the pusher touches the objects.

Every control step of DT = 0.1 s (24 physics substeps of 1/240 s):
1. a fixed camera 1 m above the tray's centre, looking straight down, renders the RGB frame x_t
   (`height` x `width`, 0.40 m of table across; row 0 is the far side, the arm enters from the
   bottom). The image is rendered `supersample` times larger and box-averaged down (anti-aliased);
2. the pushing policy chooses a_t: the commanded displacement of the end effector in the table
   plane, (dx, dy) / MAX_STEP, each in [-1, 1] (x to the image's right, y to its top);
3. inverse kinematics (pybullet.calculateInverseKinematics) turns the tip's position plus the
   displacement, kept inside the tray, into joint angles, which the joints' position servos reach
   within the step; that yields x_{t+1}. Whether the pusher touched an object during the step
   (PyBullet contact points) is the frame's flag `subset/contact`: x_{t+1} is a pushed frame.
   Whether an object in view moved more than MOVED (3 mm, a quarter pixel at 32 x 32) in the
   table plane during the step is its flag `subset/moved`: something moved in x_{t+1}.

The policy pushes: it picks an object and a direction toward a random point of the tray, moves to
a spot behind the object, then through it for a few steps, and picks again when the push is done,
now and then at random (`switch_prob`), or when it cannot reach the spot; 30% of its choices are a
move to a random point instead. AR(1) noise (`noise_std`, `noise_corr`) is added to every command.
With the defaults 65-67% of the frames x_t, t >= 1, are pushed ones and 48-52% moved ones (measured
at seed 0: contact train 64.6%, val 66.9%, test 65.5%; moved 48.0%, 52.4%, 47.8%; the datamodule's
`contact_share` and `moved_share`): the policy pushes most of the time. The two subsets overlap but
neither holds the other: 18.8% of all frames are touches that moved nothing by 3 mm (grazes, an
object held against the rim or another, where the force-limited arm stalls), and 2.1% moved an
object with no touch (it slides on after a push, or another object pushed it on).

Counterfactual frames, as in the line tracer: for the step that ends each window, the state before
a_{T-2} is saved, the action is replaced by `cf_action` = a_{T-2} turned by +-`cf_angle` degrees
(random side, same length), that step is simulated and rendered, and the state is restored
(bit-identical: the factual episode goes on unchanged).

The scene (tray, objects, arm, camera) is data/push_scene.py's; episodes, windows, workers and the
cache are data/episodes.py's, as for the line tracer.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from data import SettingError
from data.control import ActionSpace, ControlEpisode
from data.datamodule import split_seed
from data.episodes import EpisodeDataModule, positive_int
from data.push_scene import ASSETS, DT, MAX_OBJECTS, MAX_STEP, MOVED, PUSHER_RADIUS, REACH, TRAY, VIEW, Simulator, Thing, displacement, pixels, place

# Policy (commands in action units)
APPROACH_SPEED = 1.0
PUSH_SPEED = (0.5, 1.0)
PUSH_STEPS = (4, 12)
BEHIND = 0.02  # m between the pusher and the object at the spot where a push starts
APPROACH_STEPS = 25  # give up a spot not reached in this many steps
FREE_MOVES = 0.3  # of the policy's choices are a move to a random point, not a push

EXAMPLE_STEPS = (1, 2, 3, 4, 5, 6, 7, 8)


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


class PushDataModule(EpisodeDataModule):
    """Windows of pushing episodes; every split is whole episodes with scenes of its own.

    Settings are described in conf/data/push.yaml; `subset/contact` and `subset/moved` make every
    run log test/mse_contact and test/mse_moved, the error on the frames that a push made and on
    those in which an object moved (and copy-last's on the same frames).
    """

    world = "push"
    sources = (Path(__file__), Path(__file__).with_name("push_scene.py"), ASSETS / "pusharm.urdf")
    run_episode = staticmethod(run_episode)
    dt = DT

    def __init__(
        self,
        height: int = 32,
        width: int = 32,
        channels: int = 3,
        seq_len: int = 10,
        batch_size: int = 8,
        episodes: Mapping[str, int] | None = None,
        episode_length: int = 60,
        stride: int = 5,
        supersample: int = 4,
        objects: int = 3,
        noise_std: float = 0.2,
        noise_corr: float = 0.5,
        switch_prob: float = 0.03,
        cf_angle: float = 90.0,
        cache_dir: str = ".cache/bench",
        workers: int = 2,
        seed: int = 0,
        loader_workers: int = 0,
    ):
        if channels != 3:
            raise SettingError(f"channels={channels} is invalid: the push world renders RGB, set channels=3")
        positive_int("objects", objects)
        if objects > MAX_OBJECTS:
            raise SettingError(f"objects={objects} is invalid: use 1 to {MAX_OBJECTS} (more may not fit in the tray)")
        if height != width:
            raise SettingError(f"height={height}, width={width} is invalid: the camera sees a square, use equal sizes (e.g. 32 or 64)")
        if not 0 <= switch_prob <= 1:
            raise SettingError(f"switch_prob={switch_prob} is invalid: use a probability in [0, 1]")
        if not 0 < cf_angle <= 180:
            raise SettingError(f"cf_angle={cf_angle} is invalid: use a turn in (0, 180] degrees")
        super().__init__(
            height=height, width=width, seq_len=seq_len, batch_size=batch_size,
            episodes=episodes if episodes is not None else {"train": 96, "val": 12, "test": 24},
            episode_length=episode_length, stride=stride, supersample=supersample, noise_std=noise_std, noise_corr=noise_corr,
            cache_dir=cache_dir, workers=workers, seed=seed, loader_workers=loader_workers,
        )
        self.channels, self.action_dim = channels, 2
        self.objects = objects
        self.switch_prob, self.cf_angle = float(switch_prob), float(cf_angle)

    def episode_settings(self) -> EpisodeSettings:
        return EpisodeSettings(
            self.height, self.width, self.supersample, self.episode_length, self.probes(),
            self.objects, self.noise_std, self.noise_corr, self.switch_prob, self.cf_angle,
        )

    def deviations(self) -> list[str]:
        """Where this world departs from the data it stands in for (logged with every run)."""
        return [
            "simulated in PyBullet (a two-link arm whose vertical pusher moves in the table plane, "
            f"{self.objects} objects in a tray, a scripted pushing policy) in place of the recorded real-robot video of "
            "Finn et al. 2016's push data and BAIR robot pushing, which cannot be downloaded here; "
            f"{self.height} x {self.width} RGB frames, 2-D actions (the end effector's planar displacement); "
            "its numbers are not comparable with results published on those data sets"
        ]

    action_space = ActionSpace("box", 2)
    distance_unit = "cm"

    def control_episodes(self, count: int, context: int, horizon: int, seed: int, split: str = "test") -> Iterator[ControlEpisode]:
        """`count` new episodes of the `split` part (seeded from that split's seed and `seed`), each
        at a push (data/push_control.py)."""
        from data.push_control import control_episode  # it builds on this module

        found, index = 0, 0
        while found < count:
            if index >= 20 * count:
                raise SettingError(f"no push of an object within {horizon} steps in {index} episodes: lower plan.horizon or raise episode_length")
            episode = control_episode(self.episode_settings(), (split_seed(self.seed, split), seed, index), context, horizon)
            if episode:
                found += 1
                yield episode
            index += 1

    def contact_share(self, split: str = "train") -> float:
        """The share of frames x_t, t >= 1, that a push made."""
        self.setup()
        return float(self.episode_data[split]["subset/contact"][:, 1:].float().mean())

    def moved_share(self, split: str = "train") -> float:
        """The share of frames x_t, t >= 1, in which an object moved (by more than MOVED)."""
        self.setup()
        return float(self.episode_data[split]["subset/moved"][:, 1:].float().mean())

    def example_sequences(self) -> dict[str, dict]:
        """Test episode 0's first frames, with the tip's position for the action arrows."""
        self.setup()
        episode = self.episode_data["test"]
        steps = [t for t in EXAMPLE_STEPS if t < self.seq_len]
        arrows = torch_arrows(episode["tip"][0], episode["actions"][0], self.height / VIEW * MAX_STEP)
        return {
            "push": {
                "frames": episode["frames"][0, : self.seq_len], "actions": episode["actions"][0, : self.seq_len],
                "steps": steps, "labels": [f"t={t}" + (" (push)" if episode["subset/contact"][0, t] else "") for t in steps],
                "arrows": arrows[: self.seq_len],
            }
        }  # fmt: skip


def torch_arrows(tip: torch.Tensor, actions: torch.Tensor, scale: float) -> torch.Tensor:
    """[L, 4] arrows (column, row, d column, d row) in pixels: from the tip along the commanded displacement."""
    return torch.cat([tip, torch.stack([actions[:, 0], -actions[:, 1]], dim=1) * scale], dim=1)

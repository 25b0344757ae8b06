"""The paper's line-tracer world (Sec. IV-B): a small robot follows a line; predict its camera.

A differential-drive robot (assets/linetracer.urdf: two driven wheels and a ball caster) drives in
PyBullet (DIRECT mode, TinyRenderer, headless) over a floor that shows a light line (1.0) on a dark
ground (0.0). Each episode has its own closed, smooth track chosen by its seed: an ellipse, a
figure-eight or a random smooth star-shaped curve, so train, val and test never share a track.

Every control step of DT = 0.02 s (5 physics substeps of 4 ms):
1. a camera 0.10 m ahead of the axle and 0.08 m above the floor, looking straight down, renders
   the grey frame x_t (`height` x `width`, rows run forward: row 0 is farthest ahead; columns run
   from the robot's left to its right). It sees 0.06 m of floor along the rows, whatever the
   frame size. The image is rendered `supersample` times larger and box-averaged down, which
   anti-aliases the line's edges into grey levels (at 8 x 12 a plain render is binary). The
   default 4 gives a copy-last MSE within 4% of the fully anti-aliased value (0.0265 vs 0.0254;
   0.062 unsmoothed) at a quarter of the render cost of 8;
2. three line sensors under the camera (left, centre, right) read how much of the line each
   covers, and a proportional controller turns toward the line's position; AR(1) exploration
   noise (`noise_std`, `noise_corr`) is added to the two wheel commands;
3. the command a_t is executed for one step with VELOCITY_CONTROL and yields x_{t+1}. The wheels
   grip (friction 1.0), so a turn command shows in the very next frame (about 2/3 of its yaw
   rate within the step, all of it by the next).

Actions are the two wheel angular velocities (left, right) divided by MAX_WHEEL_SPEED = 20 rad/s
(0.6 m/s at the rim), clipped to [-1, 1]; the controller cruises at 0.4 (0.24 m/s).

Counterfactual frames: for the step that ends each window, the simulator state before a_{T-2}
is saved, the window's action is replaced by `cf_action` = a_{T-2} turned harder to one side,
(left - s * cf_shift, right + s * cf_shift) clipped to [-1, 1] with a random sign s, that one
step is simulated and rendered, and the state is restored (saveState/restoreState replays are
bit-identical, so the factual episode goes on unchanged).

Generation runs `workers` processes, one simulator per episode, and is bit-identical for a seed
whatever the number of workers: each episode is seeded from (split seed, episode index). Splits
are cached in `cache_dir` (see data/cache.py), keyed by every setting that changes the data,
the PyBullet version and a hash of this file, the scene's (data/linetracer_scene.py: tracks,
floor, robot and camera) and the assets, so that editing the simulator never serves stale data.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data import SettingError
from data.control import ActionSpace, ControlEpisode
from data.datamodule import split_seed
from data.episodes import EpisodeDataModule
from data.linetracer_scene import ASSETS, DT, TRACK_KINDS, Simulator, Track

# Controller (commands in action units)
CRUISE = 0.4  # both wheels on a straight line
GAIN = 0.8  # turn per unit of line position (-1 = under the left sensor, +1 = under the right)
SEARCH = 0.3  # turn toward the side where the line was last seen, once no sensor sees it
SETTLE_STEPS = 10  # steps driven before recording, so that the robot rests on its wheels

EXAMPLE_STEPS = (0, 40, 80, 120, 140)  # the paper's Fig. 9: 0, 0.8, 1.6, 2.4 and 2.8 s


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


class LineTracerDataModule(EpisodeDataModule):
    """Windows of line-tracer episodes; every split is whole episodes on tracks of its own.

    `episodes` gives the number of episodes per split, each `episode_length` frames long, cut into
    windows of `seq_len` frames every `stride` frames. Every window carries a counterfactual
    (cf_actions, cf_frames) for its last step. Settings are described in conf/data/linetracer.yaml.
    """

    world = "linetracer"
    sources = (Path(__file__), Path(__file__).with_name("linetracer_scene.py"), ASSETS / "linetracer.urdf", ASSETS / "floor.obj")
    run_episode = staticmethod(run_episode)
    channels = 1
    dt = DT

    def __init__(
        self,
        height: int = 8,
        width: int = 12,
        seq_len: int = 10,
        batch_size: int = 32,
        episodes: Mapping[str, int] | None = None,
        episode_length: int = 200,
        stride: int = 5,
        supersample: int = 4,
        noise_std: float = 0.3,
        noise_corr: float = 0.8,
        cf_shift: float = 0.5,
        tracks: Sequence[str] = TRACK_KINDS,
        cache_dir: str = ".cache/bench",
        workers: int = 2,
        seed: int = 0,
        loader_workers: int = 0,
    ):
        if not 0 < cf_shift <= 2:
            raise SettingError(f"cf_shift={cf_shift} is invalid: use a turn in (0, 2] action units")
        tracks = tuple(tracks)
        if not tracks or not set(tracks) <= set(TRACK_KINDS):
            raise SettingError(f"tracks={list(tracks)} is invalid: use a non-empty list of {', '.join(TRACK_KINDS)}")
        super().__init__(
            height=height, width=width, seq_len=seq_len, batch_size=batch_size,
            episodes=episodes if episodes is not None else {"train": 60, "val": 8, "test": 16},
            episode_length=episode_length, stride=stride, supersample=supersample, noise_std=noise_std, noise_corr=noise_corr,
            cache_dir=cache_dir, workers=workers, seed=seed, loader_workers=loader_workers,
        )
        self.action_dim = 2
        self.cf_shift, self.tracks = float(cf_shift), tracks

    def episode_settings(self) -> EpisodeSettings:
        return EpisodeSettings(
            self.height, self.width, self.supersample, self.episode_length, self.probes(),
            self.noise_std, self.noise_corr, self.cf_shift, self.tracks,
        )

    action_space = ActionSpace("box", 2)
    distance_unit = "cm"

    def control_episodes(self, count: int, context: int, horizon: int, seed: int, split: str = "test") -> Iterator[ControlEpisode]:
        """`count` new episodes of the `split` part (seeded from that split's seed and `seed`), each at a
        step of its own (data/linetracer_control.py)."""
        from data.linetracer_control import control_episode  # it builds on this module

        settings = self.episode_settings()
        for index in range(count):
            yield control_episode(settings, (split_seed(self.seed, split), seed, index), context, horizon)

    def example_sequences(self) -> dict[str, dict]:
        """The paper's Fig. 9: test episode 0 at 0, 0.8, 1.6, 2.4 and 2.8 s (steps that the episode holds)."""
        self.setup()
        steps = [t for t in EXAMPLE_STEPS if t < self.episode_length]
        episode = {key: value[0, : steps[-1] + 1] for key, value in self.episode_data["test"].items() if key in ("frames", "actions")}
        return {"track": {**episode, "steps": steps, "labels": [f"{t * DT:g} s" for t in steps]}}

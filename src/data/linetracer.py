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
the PyBullet version and a hash of this file and the assets, so that editing the simulator never
serves stale data.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
from PIL import Image, ImageDraw

from data import SettingError
from data.control import ActionSpace, ControlEpisode
from data.datamodule import split_seed
from data.episodes import EpisodeDataModule

ASSETS = Path(__file__).parent / "assets"

# Time and actuation
DT = 0.02  # s per control step and per frame, as in the paper
SUBSTEPS = 5  # physics steps of DT / 5 = 4 ms per control step
MAX_WHEEL_SPEED = 20.0  # rad/s: the action scale
MOTOR_FORCE = 1.0  # N m: the wheels reach their commanded speed within a substep
WHEEL_RADIUS = 0.03  # m, as in the URDF

# Controller (commands in action units)
CRUISE = 0.4  # both wheels on a straight line
GAIN = 0.8  # turn per unit of line position (-1 = under the left sensor, +1 = under the right)
SEARCH = 0.3  # turn toward the side where the line was last seen, once no sensor sees it
SETTLE_STEPS = 10  # steps driven before recording, so that the robot rests on its wheels

# Floor and sensors (metres)
LINE_WIDTH = 0.02
SENSOR_AHEAD = 0.10  # sensors lie under the camera
SENSOR_SPACING = 0.02  # between neighbouring sensors
SENSOR_RADIUS = 0.01  # a sensor reads the fraction of its aperture's width that the line covers
TEXEL = 0.001  # floor texture resolution
MARGIN = 0.3  # floor beyond the track's bounding box
MIN_RADIUS = 0.25  # tracks are scaled until their tightest curve has at least this radius
TRACK_SPACING = 0.005  # between the points of a track's polyline

# Camera: the view covers VIEW_LENGTH of floor along the rows from CAMERA_HEIGHT (the URDF's
# `camera` frame: 0.05 m above the axle, which is WHEEL_RADIUS above the floor).
CAMERA_HEIGHT = 0.08
VIEW_LENGTH = 0.06

TRACK_KINDS = ("ellipse", "figure8", "random")
EXAMPLE_STEPS = (0, 40, 80, 120, 140)  # the paper's Fig. 9: 0, 0.8, 1.6, 2.4 and 2.8 s


# ---------------------------------------------------------------------------------------------
# Tracks


def track_shape(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A closed curve of the given kind, [K, 2] metres, before scaling and resampling."""
    t = np.linspace(0.0, 2 * np.pi, 2048, endpoint=False)
    if kind == "ellipse":
        a = rng.uniform(0.5, 0.9)
        x, y = a * np.cos(t), a * rng.uniform(0.6, 1.0) * np.sin(t)
    elif kind == "figure8":  # x = a sin t, y = b sin 2t crosses itself once, at the origin
        a = rng.uniform(0.9, 1.1)  # its curves are tightest (radius about a / 4) for b near a / 3
        x, y = a * np.sin(t), a * rng.uniform(0.28, 0.38) * np.sin(2 * t)
    else:  # "random": a star-shaped curve r(t) = 1 + sum_k c_k cos(k t + phi_k), k = 2..4
        k = np.arange(2, 5)[:, None]
        radius = 1 + np.sum(rng.uniform(0, 0.3, (3, 1)) / k * np.cos(k * t + rng.uniform(0, 2 * np.pi, (3, 1))), axis=0)
        x, y = 0.6 * radius * np.cos(t), 0.6 * radius * np.sin(t)
    angle = rng.uniform(0, 2 * np.pi)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return np.stack([x, y], axis=1) @ rotation.T


def min_radius(points: np.ndarray) -> float:
    """The smallest radius of curvature of a closed curve sampled at [K, 2] points."""
    d1 = (np.roll(points, -1, 0) - np.roll(points, 1, 0)) / 2
    d2 = np.roll(points, -1, 0) - 2 * points + np.roll(points, 1, 0)
    curvature = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    return float(1 / curvature.max())


def resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points at equal arc-length `spacing` (about) along a closed curve."""
    closed = np.vstack([points, points[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    s = np.linspace(0.0, arc[-1], int(np.ceil(arc[-1] / spacing)), endpoint=False)
    return np.stack([np.interp(s, arc, closed[:, 0]), np.interp(s, arc, closed[:, 1])], axis=1)


class Track:
    """A closed line on the floor, given by its centreline: a polyline of [K, 2] points (metres)."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self.segments = np.roll(points, -1, axis=0) - points  # point k to point k + 1
        self.squared_lengths = np.sum(self.segments**2, axis=1)

    @classmethod
    def random(cls, kind: str, rng: np.random.Generator) -> Track:
        """A track of the given kind, scaled so that no curve is tighter than MIN_RADIUS."""
        points = track_shape(kind, rng)
        points *= max(1.0, MIN_RADIUS / min_radius(points))
        return cls(resample(points, TRACK_SPACING))

    def distance(self, queries: np.ndarray) -> np.ndarray:
        """Distance from each of [Q, 2] points to the centreline."""
        offsets = queries[:, None] - self.points  # [Q, K, 2]
        along = np.clip(np.sum(offsets * self.segments, axis=-1) / self.squared_lengths, 0.0, 1.0)
        gaps = offsets - along[..., None] * self.segments
        return np.sqrt(np.min(np.sum(gaps**2, axis=-1), axis=1))


@dataclass(frozen=True)
class Floor:
    """The square of floor under a track: its lower-left corner and side (metres)."""

    x0: float
    y0: float
    side: float

    @classmethod
    def around(cls, track: Track) -> Floor:
        low, high = track.points.min(axis=0) - MARGIN, track.points.max(axis=0) + MARGIN
        side = float(np.max(high - low))
        return cls(float(low[0]), float(low[1]), side)

    def texels(self, points: np.ndarray) -> np.ndarray:
        """Texture (column, row) of world points: row 0 is the floor's +y edge (how PyBullet maps it)."""
        return np.stack([(points[:, 0] - self.x0) / TEXEL - 0.5, (self.y0 + self.side - points[:, 1]) / TEXEL - 0.5], axis=1)

    def draw(self, track: Track, path: Path) -> None:
        """Write the floor's texture: the track as a LINE_WIDTH light line on dark ground."""
        size = int(np.ceil(self.side / TEXEL))
        image = Image.new("L", (size, size), 0)
        corners = [tuple(point) for point in self.texels(np.vstack([track.points, track.points[:1]]))]
        ImageDraw.Draw(image).line(corners, fill=255, width=round(LINE_WIDTH / TEXEL))
        image.save(path)


# ---------------------------------------------------------------------------------------------
# Simulator


def yaw_quaternion(yaw: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


class Simulator:
    """One PyBullet world in DIRECT mode: a textured floor and the line-tracer robot.

    Use as a context manager; it owns a physics client and a folder for the floor's texture.
    """

    def __init__(self, height: int, width: int, supersample: int):
        self.height, self.width, self.supersample = height, width, supersample
        self.client = pybullet.connect(pybullet.DIRECT)
        self.folder = tempfile.TemporaryDirectory(prefix="linetracer-")
        # Square pixels; the vertical field of view spans the rows, which run forward.
        fov = np.degrees(2 * np.arctan(VIEW_LENGTH / 2 / CAMERA_HEIGHT))
        self.projection = pybullet.computeProjectionMatrixFOV(fov, width / height, 0.01, 1.0, physicsClientId=self.client)

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc_info) -> None:
        pybullet.disconnect(self.client)
        self.folder.cleanup()

    def reset(self, track: Track, x: float, y: float, yaw: float) -> None:
        """A fresh world: the floor showing `track`, the robot on its wheels at (x, y) heading `yaw`."""
        c = self.client
        pybullet.resetSimulation(physicsClientId=c)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(DT / SUBSTEPS, physicsClientId=c)
        self.track = track
        self._load_floor(track)
        self.robot = pybullet.loadURDF(
            str(ASSETS / "linetracer.urdf"), [x, y, WHEEL_RADIUS], yaw_quaternion(yaw), physicsClientId=c
        )
        joints = range(pybullet.getNumJoints(self.robot, physicsClientId=c))
        names = {pybullet.getJointInfo(self.robot, j, physicsClientId=c)[12].decode(): j for j in joints}  # by child link
        self.wheels = [names["left_wheel"], names["right_wheel"]]
        self.camera = names["camera"]

    def _load_floor(self, track: Track) -> None:
        # A quad with UVs 0..1 shows the texture once (plane.urdf would tile it); the texture is
        # loaded from a file because changeTexture does not apply in DIRECT mode.
        floor = Floor.around(track)
        texture = Path(self.folder.name) / "floor.bmp"  # uncompressed: quick to write and to load
        floor.draw(track, texture)
        c = self.client
        visual = pybullet.createVisualShape(
            pybullet.GEOM_MESH, fileName=str(ASSETS / "floor.obj"), meshScale=[floor.side, floor.side, 1], physicsClientId=c
        )
        centre = [floor.x0 + floor.side / 2, floor.y0 + floor.side / 2, 0]
        collision = pybullet.createCollisionShape(pybullet.GEOM_PLANE, physicsClientId=c)
        body = pybullet.createMultiBody(0, collision, visual, centre, physicsClientId=c)
        # Grip (wheels 1.0 times floor 1.0): at PyBullet's default 0.5 the wheels slip and a turn
        # command needs about 4 steps to take effect, instead of about 1.
        pybullet.changeDynamics(body, -1, lateralFriction=1.0, physicsClientId=c)
        texture_id = pybullet.loadTexture(str(texture), physicsClientId=c)
        pybullet.changeVisualShape(body, -1, textureUniqueId=texture_id, rgbaColor=[1, 1, 1, 1], physicsClientId=c)

    def pose(self) -> tuple[float, float, float]:
        """The axle's middle (x, y) and the heading yaw."""
        position, orientation = pybullet.getBasePositionAndOrientation(self.robot, physicsClientId=self.client)
        return position[0], position[1], pybullet.getEulerFromQuaternion(orientation)[2]

    def sensors(self) -> np.ndarray:
        """Readings in [0, 1] of the left, centre and right line sensors."""
        x, y, yaw = self.pose()
        forward, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        offsets = SENSOR_SPACING * np.array([1.0, 0.0, -1.0])
        points = np.array([x, y]) + SENSOR_AHEAD * forward + offsets[:, None] * left
        distance = self.track.distance(points)
        return np.clip((LINE_WIDTH / 2 + SENSOR_RADIUS - distance) / (2 * SENSOR_RADIUS), 0.0, 1.0)

    def step(self, action: np.ndarray) -> None:
        """Run the wheel command `action` (left, right in [-1, 1]) for one control step."""
        pybullet.setJointMotorControlArray(
            self.robot, self.wheels, pybullet.VELOCITY_CONTROL,
            targetVelocities=list(MAX_WHEEL_SPEED * np.asarray(action, dtype=float)),
            forces=[MOTOR_FORCE, MOTOR_FORCE], physicsClientId=self.client,
        )
        for _ in range(SUBSTEPS):
            pybullet.stepSimulation(physicsClientId=self.client)

    def render(self) -> np.ndarray:
        """The camera's grey frame [height, width] in [0, 1], box-averaged from the supersampled render."""
        c, s = self.client, self.supersample
        position, orientation = pybullet.getLinkState(self.robot, self.camera, computeForwardKinematics=True, physicsClientId=c)[4:6]
        axes = np.reshape(pybullet.getMatrixFromQuaternion(orientation), (3, 3))  # columns: x, y, z
        target = np.asarray(position) - axes[:, 2]  # straight down the camera's -z
        view = pybullet.computeViewMatrix(position, target, axes[:, 0], physicsClientId=c)  # image up = forward
        # Ambient light only: the flat floor then shows exactly its texture, 0 or 255.
        _, _, rgba, _, _ = pybullet.getCameraImage(
            self.width * s, self.height * s, view, self.projection,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK, shadow=0,
            lightAmbientCoeff=1.0, lightDiffuseCoeff=0.0, lightSpecularCoeff=0.0, physicsClientId=c,
        )
        grey = np.reshape(rgba, (self.height * s, self.width * s, 4))[..., :3].mean(axis=-1) / 255.0
        return grey.reshape(self.height, s, self.width, s).mean(axis=(1, 3)).astype(np.float32)

    def probe(self, action: np.ndarray) -> np.ndarray:
        """The frame that `action` would produce from the current state, which is left unchanged."""
        state = pybullet.saveState(physicsClientId=self.client)
        self.step(action)
        frame = self.render()
        pybullet.restoreState(state, physicsClientId=self.client)
        pybullet.removeState(state, physicsClientId=self.client)
        return frame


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
    sources = (Path(__file__), ASSETS / "linetracer.urdf", ASSETS / "floor.obj")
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

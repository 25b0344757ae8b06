"""The line tracer's scene in PyBullet: its tracks, the floor that shows them, the robot and its camera.

policy.py drives it (the line-following controller, the episodes and their counterfactual
probes), and world.py is the datamodule.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet
from PIL import Image, ImageDraw

from data.episodes import BulletScene

ASSETS = Path(__file__).parents[1] / "assets"  # data/assets, shared by the worlds

# Time and actuation
DT = 0.02  # s per control step and per frame, as in the paper
SUBSTEPS = 5  # physics steps of DT / 5 = 4 ms per control step
MAX_WHEEL_SPEED = 20.0  # rad/s: the action scale
MOTOR_FORCE = 1.0  # N m: the wheels reach their commanded speed within a substep
WHEEL_RADIUS = 0.03  # m, as in the URDF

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


class Simulator(BulletScene):
    """A textured floor and the line-tracer robot.

    Use as a context manager; it owns a physics client and a folder for the floor's texture.
    """

    def __init__(self, height: int, width: int, supersample: int):
        super().__init__(height, width, supersample)
        self.folder = tempfile.TemporaryDirectory(prefix="linetracer-")
        # Square pixels; the vertical field of view spans the rows, which run forward.
        fov = np.degrees(2 * np.arctan(VIEW_LENGTH / 2 / CAMERA_HEIGHT))
        self.projection = pybullet.computeProjectionMatrixFOV(fov, width / height, 0.01, 1.0, physicsClientId=self.client)

    def __exit__(self, *exc_info) -> None:
        super().__exit__(*exc_info)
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

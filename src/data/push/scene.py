"""The push world's scene in PyBullet: the tray and its objects, the two-link arm and the camera.

policy.py drives it (the pushing policy, the episodes and their counterfactual probes), and
world.py is the datamodule. Everything here is what an episode's frames are made of; the constants
are named in docs/worlds.md (e.g. scene.MOVED, scene.JOINT_FORCE).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet

from data.episodes import BulletScene

ASSETS = Path(__file__).parents[1] / "assets"  # data/assets, shared by the worlds

# Time and actuation
DT = 0.1  # s per control step and per frame
SUBSTEPS = 24  # physics steps of 1/240 s, PyBullet's default
MAX_STEP = 0.03  # m: an action of 1 moves the tip 3 cm in one step (2.4 pixels at 32 x 32)
# N m: a force-limited servo. Enough to push the heaviest object (0.8 kg at friction 0.5: about 4 N
# at the tip, 0.6 m out), too little to squeeze an object pinned against the rim up and over it: at
# 200 N m, 26 of seed 0's 132 episodes lost an object over the 3 cm rim, at 20 none. The tip now
# falls more than 5 mm short of its step's target in 16% of steps (9% at 200): a push against a
# pinned object stalls, as a real arm's would.
JOINT_FORCE = 20.0
POSITION_GAIN = 1.0  # of the servos: the tip keeps up with its waypoints (PyBullet's default 0.1 makes 66% of each step)
TIP_HEIGHT = 0.01  # m above the table: the pusher's bottom (pusharm.urdf)
PUSHER_RADIUS = 0.015
ARM_BASE = (0.0, -0.40)  # beside the tray, below the image's bottom edge

# Table, tray and camera (metres)
TRAY = 0.19  # half the inside width of the rim
RIM = (0.01, 0.03)  # the rim's thickness and height
REACH = TRAY - PUSHER_RADIUS - 0.005  # the tip's targets stay within +-REACH of the centre
VIEW = 0.40  # table seen across the frame
CAMERA_HEIGHT = 1.0
TABLE_COLOUR = (0.78, 0.72, 0.62)
RIM_COLOUR = (0.45, 0.35, 0.28)

# `subset/moved`: x_{t+1} is a moved frame if step t displaced an object in view (its centre within
# +-VIEW/2 before or after the step) by more than MOVED in the table plane. 3 mm is about one pixel
# of the 4x supersampled render (3.1 mm) and 0.24 pixels at 32 x 32; smaller moves may change no
# rendered pixel. Measured over the default episodes of seed 0 (all splits, 7,788 frames x_t, t >= 1):
# per-step largest displacement is < 0.01 mm (at rest) in 27% of frames, 0.01-3 mm in 20%, 3-50 mm
# (the tip pushes at 15-30 mm a step) in 50%; frames flagged at 0.1 mm: 65%, 1 mm: 58%, 3 mm: 52%,
# 5 mm: 48%, 10 mm (0.8 px): 39% (pushed frames: 61%); measured before JOINT_FORCE was limited.
# Left out: objects out of view (none leaves the tray since then).
MOVED = 0.003  # m: 0.24 pixels at 32 x 32

# Objects: shapes and colours an episode's seed chooses from, half-sizes and masses it draws.
SHAPES = ("box", "cylinder", "long_box")
COLOURS = ((0.85, 0.15, 0.15), (0.15, 0.65, 0.25), (0.15, 0.3, 0.85), (0.95, 0.8, 0.1), (0.75, 0.2, 0.75), (0.1, 0.75, 0.8))
HALF_SIZE = (0.025, 0.035)
HEIGHT = 0.04
MASS = (0.1, 0.8)  # kg
FRICTION = 0.5  # objects on the table
MAX_OBJECTS = 4  # 5 long boxes may not fit in the tray at all
SETTLE_STEPS = 3  # steps with the arm still before recording: objects come to rest on the table


@dataclass(frozen=True)
class Thing:
    """An object on the table: its shape, half-size (the radius of a cylinder; a long box is twice
    as long as wide), colour and mass."""

    shape: str
    half: float
    colour: tuple[float, float, float]
    mass: float

    @property
    def radius(self) -> float:
        """Of a circle around it in the table plane."""
        return self.half * (np.sqrt(5) if self.shape == "long_box" else np.sqrt(2) if self.shape == "box" else 1.0)


def place(count: int, rng: np.random.Generator) -> tuple[list[Thing], np.ndarray, np.ndarray, np.ndarray]:
    """`count` objects with distinct colours at positions [count, 2] and yaws [count] whose circles
    do not overlap each other or the rim, and a start position of the tip clear of them."""
    colours = rng.choice(len(COLOURS), size=count, replace=False)
    things = [
        Thing(SHAPES[rng.integers(len(SHAPES))], float(rng.uniform(*HALF_SIZE)), COLOURS[c], float(rng.uniform(*MASS))) for c in colours
    ]
    radii = [thing.radius for thing in things] + [PUSHER_RADIUS]  # the tip last
    positions: list[np.ndarray] = []
    while len(positions) < len(radii):  # rejection sampling, one object after the other
        index, radius = len(positions), radii[len(positions)]
        limit = (REACH if index == count else TRAY - 0.005) - radius
        for _ in range(10_000):
            point = rng.uniform(-limit, limit, 2)
            if all(np.linalg.norm(point - other) > radius + radii[i] + 0.01 for i, other in enumerate(positions)):
                positions.append(point)
                break
        else:  # the objects placed so far leave no room for this one: place them all again
            positions = []
    return things, np.array(positions[:-1]), rng.uniform(0, np.pi, count), positions[-1]


def yaw_quaternion(yaw: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


class Simulator(BulletScene):
    """The tray, its objects and the arm. Use as a context manager."""

    def __init__(self, height: int, width: int, supersample: int):
        super().__init__(height, width, supersample)
        c = self.client
        fov = np.degrees(2 * np.arctan(VIEW / 2 / CAMERA_HEIGHT))  # across the rows; square pixels
        self.projection = pybullet.computeProjectionMatrixFOV(fov, width / height, 0.1, 2.0, physicsClientId=c)
        self.view = pybullet.computeViewMatrix([0, 0, CAMERA_HEIGHT], [0, 0, 0], [0, 1, 0], physicsClientId=c)

    def _static_box(self, centre, half_extents, colour) -> None:
        c = self.client
        collision = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half_extents, physicsClientId=c)
        visual = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=half_extents, rgbaColor=[*colour, 1], physicsClientId=c)
        pybullet.createMultiBody(0, collision, visual, centre, physicsClientId=c)

    def reset(self, things: Sequence[Thing], positions: np.ndarray, yaws: np.ndarray, tip: np.ndarray) -> None:
        """A fresh world: `things` at `positions` turned by `yaws`, the tip over `tip`."""
        c = self.client
        pybullet.resetSimulation(physicsClientId=c)
        pybullet.setGravity(0, 0, -9.81, physicsClientId=c)
        pybullet.setTimeStep(DT / SUBSTEPS, physicsClientId=c)
        # Broadphase pairs in a fixed order: without it the pairs that a probe's contacts created
        # change the solver's order after restoreState, and the factual episode drifts (seen here).
        pybullet.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=c)
        self._static_box([0, 0, -0.01], [0.5, 0.5, 0.01], TABLE_COLOUR)  # the table: its top is z = 0
        thickness, rim_height = RIM
        for axis in range(2):
            for side in (-1, 1):
                centre, half = [0.0, 0.0, rim_height / 2], [TRAY + 2 * thickness, TRAY + 2 * thickness, rim_height / 2]
                centre[axis], half[axis] = side * (TRAY + thickness), thickness
                self._static_box(centre, half, RIM_COLOUR)
        self.objects = [self._add(thing, position, yaw) for thing, position, yaw in zip(things, positions, yaws)]
        self.arm = pybullet.loadURDF(str(ASSETS / "pusharm.urdf"), [*ARM_BASE, 0], useFixedBase=True, physicsClientId=c)
        joints = range(pybullet.getNumJoints(self.arm, physicsClientId=c))
        names = {pybullet.getJointInfo(self.arm, j, physicsClientId=c)[12].decode(): j for j in joints}  # by child link
        self.joints, self.pusher, self.tip_link = [names["upper_arm"], names["forearm"]], names["pusher"], names["tip"]
        for joint, angle in zip(self.joints, self._angles(tip)):
            pybullet.resetJointState(self.arm, joint, angle, physicsClientId=c)
        for _ in range(SETTLE_STEPS):
            self.step(np.zeros(2))

    def _add(self, thing: Thing, position: np.ndarray, yaw: float) -> int:
        c = self.client
        if thing.shape == "cylinder":
            shape = {"shapeType": pybullet.GEOM_CYLINDER, "radius": thing.half}
            collision = pybullet.createCollisionShape(height=HEIGHT, **shape, physicsClientId=c)
            visual = pybullet.createVisualShape(length=HEIGHT, rgbaColor=[*thing.colour, 1], **shape, physicsClientId=c)
        else:
            long = 2.0 if thing.shape == "long_box" else 1.0
            shape = {"shapeType": pybullet.GEOM_BOX, "halfExtents": [thing.half * long, thing.half, HEIGHT / 2]}
            collision = pybullet.createCollisionShape(**shape, physicsClientId=c)
            visual = pybullet.createVisualShape(rgbaColor=[*thing.colour, 1], **shape, physicsClientId=c)
        body = pybullet.createMultiBody(thing.mass, collision, visual, [*position, HEIGHT / 2], yaw_quaternion(yaw), physicsClientId=c)
        pybullet.changeDynamics(body, -1, lateralFriction=FRICTION, physicsClientId=c)
        return body

    def _angles(self, tip: np.ndarray) -> list[float]:
        """Joint angles that put the tip over `tip` (x, y), by PyBullet's inverse kinematics."""
        target = [float(tip[0]), float(tip[1]), TIP_HEIGHT]
        return list(pybullet.calculateInverseKinematics(
            self.arm, self.tip_link, target, maxNumIterations=100, residualThreshold=1e-7, physicsClientId=self.client
        ))  # fmt: skip

    def tip(self) -> np.ndarray:
        """The end effector's (x, y) in the table plane."""
        return np.array(pybullet.getLinkState(self.arm, self.tip_link, computeForwardKinematics=True, physicsClientId=self.client)[4][:2])

    def positions(self) -> np.ndarray:
        """The objects' (x, y), [objects, 2]."""
        return np.array([pybullet.getBasePositionAndOrientation(body, physicsClientId=self.client)[0][:2] for body in self.objects])

    def step(self, action: np.ndarray) -> bool:
        """Move the tip by `action` * MAX_STEP (kept inside the tray) for one control step: inverse
        kinematics gives the joint angles there, and the servos follow a straight line to them in
        joint space at constant speed (nearly straight for the tip over 3 cm), one waypoint per
        substep, so that a push is steady rather than a kick. Returns whether the pusher touched an
        object on the way."""
        c = self.client
        start = np.array([pybullet.getJointState(self.arm, joint, physicsClientId=c)[0] for joint in self.joints])
        end = np.array(self._angles(np.clip(self.tip() + MAX_STEP * np.asarray(action, dtype=float), -REACH, REACH)))
        touched = False
        for k in range(1, SUBSTEPS + 1):
            pybullet.setJointMotorControlArray(
                self.arm, self.joints, pybullet.POSITION_CONTROL, targetPositions=list(start + (end - start) * k / SUBSTEPS),
                forces=[JOINT_FORCE] * 2, positionGains=[POSITION_GAIN] * 2, physicsClientId=c,
            )
            pybullet.stepSimulation(physicsClientId=c)
            touched = touched or any(pybullet.getContactPoints(self.arm, body, self.pusher, -1, physicsClientId=c) for body in self.objects)
        return touched

    def render(self) -> np.ndarray:
        """The camera's RGB frame [3, height, width] in [0, 1], box-averaged from the supersampled render."""
        s = self.supersample
        _, _, rgba, _, _ = pybullet.getCameraImage(
            self.width * s, self.height * s, self.view, self.projection,
            renderer=pybullet.ER_TINY_RENDERER, flags=pybullet.ER_NO_SEGMENTATION_MASK, shadow=0,
            lightDirection=[0.4, -0.3, 1.0], lightAmbientCoeff=0.6, lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0,
            physicsClientId=self.client,
        )
        rgb = np.reshape(rgba, (self.height * s, self.width * s, 4))[..., :3] / 255.0
        return rgb.reshape(self.height, s, self.width, s, 3).mean(axis=(1, 3)).transpose(2, 0, 1).astype(np.float32)


def displacement(before: np.ndarray, after: np.ndarray) -> float:
    """The largest distance an object moved in the table plane between `before` and `after`
    ([objects, 2], `Simulator.positions()`), among the objects in view (centre within +-VIEW/2)
    at either time; 0.0 if none is."""
    seen = (np.abs(before) <= VIEW / 2).all(axis=1) | (np.abs(after) <= VIEW / 2).all(axis=1)
    moved = np.linalg.norm(after - before, axis=1)[seen]
    return float(moved.max()) if moved.size else 0.0


def pixels(point: np.ndarray, height: int, width: int) -> np.ndarray:
    """(column, row) in the frame of a point in the table plane (row 0 is the far side, +y)."""
    scale = height / VIEW  # pixels per metre at the table
    return np.array([width / 2 + point[0] * scale - 0.5, height / 2 - point[1] * scale - 0.5])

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
the PyBullet version and a hash of the world's files (world.py, policy.py, and scene.py: tracks,
floor, robot and camera) and the assets, so that editing the simulator never serves stale data.
"""

from data.linetracer.world import LineTracerDataModule

__all__ = ["LineTracerDataModule"]

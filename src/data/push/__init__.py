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

The scene (tray, objects, arm, camera) is scene.py's, the policy and one episode policy.py's, the
datamodule world.py's; episodes, windows, workers and the cache are data/episodes.py's, as for the
line tracer.
"""

from data.push.world import PushDataModule

__all__ = ["PushDataModule"]

# A robot arm pushing objects on a table (Finn et al. 2016, BAIR robot pushing), simulated with
# PyBullet (headless, TinyRenderer): a two-link arm's pusher moves in the table plane at a fixed
# height and pushes 3 objects of different colours, shapes and masses; frames are RGB from a fixed
# camera above. One frame and one action every 0.1 s. Actions: the commanded (dx, dy) of the end
# effector divided by 3 cm, in [-1, 1] (x to the image's right, y to its top). Every run also
# logs test/mse_contact, the error on the frames that a push made (the pusher touched an object),
# and test/mse_moved, on the frames in which an object in view moved more than 3 mm (push.MOVED).
# Measured at seed 0 (frames x_t, t >= 1): contact train 64.6%, val 66.9%, test 65.5%; moved 48.0%,
# 52.4%, 47.8% (of train frames 2.1% moved with no touch, 18.8% touched and moved nothing).
# The first run generates every split (7,920 frames, about 40 s with 2 workers) and caches it.
_target_: data.push.PushDataModule
height: 32                # frame rows (the camera sees 0.40 m of table); 64 works too (height = width)
width: 32
channels: 3               # RGB; the models' input channels follow it
seq_len: 10               # frames per window T
stride: 5                 # a window starts every `stride` frames of an episode (windows overlap)
batch_size: 8             # chosen on val: afa, default run (8 epochs), seed 0, val/mse 0.00239 at 8 against 0.00275 at 16
episodes: {train: 96, val: 12, test: 24}   # episodes per split; each has its own scene
episode_length: 60        # frames per episode (6 s)
supersample: 4            # render 4x larger (128 x 128) and box-average down: anti-aliased edges
objects: 3                # objects on the table, 1 to 4, each its own colour
noise_std: 0.2            # exploration noise on each command (action units, std at every step)
noise_corr: 0.5           # its correlation from one step to the next (AR(1))
switch_prob: 0.03         # chance per step that the policy picks another object and direction
cf_angle: 90              # counterfactual: a_{T-2} turned by +-90 degrees (random side), same length
cache_dir: .cache/bench   # generated splits, relative to the working directory; must be writable to generate
workers: 2                # generator processes (the data do not depend on it)
seed: ${seed}
loader_workers: 0         # DataLoader processes

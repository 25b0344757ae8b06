# The paper's line-tracer world (Sec. IV-B), simulated with PyBullet (headless, TinyRenderer):
# a differential-drive robot follows a light line on a dark floor; frames are its downward camera.
# One frame and one action every 0.02 s. Actions: the (left, right) wheel angular velocities
# divided by 20 rad/s (0.6 m/s at the rim), in [-1, 1]. The first run generates every split
# (about 17k frames with 2 workers) and caches it; later runs load it in well under a second.
_target_: data.linetracer.LineTracerDataModule
height: 8                 # frame rows; rows run forward, row 0 farthest ahead (the camera sees 6 cm)
width: 12                 # frame columns, from the robot's left to its right
seq_len: 10               # frames per window T
stride: 5                 # a window starts every `stride` frames of an episode (windows overlap)
batch_size: 32
episodes: {train: 60, val: 8, test: 16}   # episodes per split; each has its own track
episode_length: 200       # frames per episode (4 s); the figures need at least 141 (Fig. 9: 0-2.8 s)
tracks: [ellipse, figure8, random]       # kinds of closed track an episode's seed chooses from
supersample: 4            # render 4x larger (48 x 32) and box-average down: anti-aliased grey edges.
                          # Measured (copy-last MSE; renders/s): 1: 0.062 (binary), 7,400/s; 2: 0.033;
                          # 4: 0.0265, 2,200/s; 8: 0.0254, 590/s; 16: 0.0254. 4 is within 4% of
                          # converged at a quarter of the cost of 8.
noise_std: 0.3            # exploration noise on each wheel command (action units, std at every step)
noise_corr: 0.8           # its correlation from one step to the next (AR(1)); 0 = fresh every step
cf_shift: 0.5             # counterfactual: a_{T-2} turned harder by +-0.5 per wheel (random side), clipped
cache_dir: .cache/bench   # generated splits, relative to the working directory; must be writable to generate
workers: 2                # generator processes (the data do not depend on it)
seed: ${seed}
loader_workers: 0         # DataLoader processes

# @package _global_
# The paper's line-tracer robot (Sec. IV-B) with every setting it states, and what was chosen where
# it states none. Stated, and set here: 8 x 12 grey frames every 0.02 s; the wheel velocities as
# actions; a 3-layer AFA-PredNet (8 x 12 allows at most 3: each layer halves the frame); 4 hidden
# units in the action MLP; training "followed a similar procedure as the previous experiment", so
# its learning rate 0.001, Tab. I's kernel 3, and 100,000 optimizer steps (trainer.max_steps, no epoch
# limit), where the default run trains 584.
# Not stated, chosen: PyBullet instead of V-REP (conf/data/linetracer.yaml); PredNet's loss (error_power
# 1, see paper_minimal.yaml); Adam; batch 32; 10-frame windows; channels doubling per layer
# (16, 32); 2 generative units, as in the minimal world.
# Cost here: docs/sweeps.md, "Paper presets". A slice: python -m bench +experiment=paper_linetracer trainer.max_steps=1000
#   python -m bench -m +experiment=paper_linetracer seed=0,1,2
defaults:
  - override /data: linetracer
  - override /model: afa

model:
  stack_sizes: [1, 16, 32]
  r_stack_sizes: [16, 16, 32]
  layer_loss_weights: [1.0, 0.0, 0.0]   # L_0, one weight per layer
  kernel_size: 3
  num_gu: 2
  mlp_hidden: 4
  error_power: 1

report:
  contrasts: ["* / copy-last"]

optim:
  lr: 0.001

trainer:
  max_steps: 100000
  max_epochs: null

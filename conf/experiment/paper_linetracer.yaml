# @package _global_
# The paper's line-tracer robot (Sec. IV-B): 8 x 12 grey frames every 0.02 s, the wheel velocities
# as actions, AFA-PredNet with 3 layers (8 x 12 allows at most 3: each layer halves the frame),
# 4 MLP hidden units, lr 0.001. The paper gives no channel counts; these double per layer.
#   python -m bench +experiment=paper_linetracer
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

optim:
  lr: 0.001

# @package _global_
# The paper's minimal world (Sec. IV-A) with the settings it gives: 8 x 12 frames, one object moved
# right or down by a two-neuron action, AFA-PredNet with 2 layers, kernel 3 (padding 1, pooling 2),
# 2 generative units, 4 MLP hidden units, lr 0.001. The paper does not give channel counts, the
# action policy or the sequence length; those stay at this project's defaults (conf/model/prednet.yaml,
# conf/data/minimal.yaml). It trains "up to 100,000 iterations": set trainer.max_steps=100000 for that.
#   python -m bench +experiment=paper_minimal
defaults:
  - override /data: minimal
  - override /model: afa

data:
  height: 8
  width: 12
  actions: right_down

model:
  stack_sizes: [1, 16]          # 2 layers; layer 0 is the grey frame
  r_stack_sizes: [16, 16]
  layer_loss_weights: [1.0, 0.0]
  kernel_size: 3
  num_gu: 2
  mlp_hidden: 4

optim:
  lr: 0.001

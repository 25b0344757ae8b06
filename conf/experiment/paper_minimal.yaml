# @package _global_
# The paper's minimal world (Sec. IV-A) with every setting it states, and what was chosen where it
# states none. Stated, and set here: 8 x 12 frames; one object moved right or down by a two-neuron
# action; a 2-layer AFA-PredNet; CNN kernel 3 x 3, padding 1, pooling 2 x 2 (Tab. I); 2 generative
# units; 4 hidden units in the action MLP; learning rate 0.001; "the maximum iteration was set to be
# 100,000": 100,000 optimizer steps (trainer.max_steps, with no epoch limit), where the default run
# trains 512.
# Not stated, chosen: the loss is PredNet's (mean of the error units E, error_power 1; the default's
# error_power 2 is this project's deviation, which learns sparse frames faster); Adam (PredNet's
# optimizer); batch 32, 10-frame sequences, i.i.d. random actions and the channel counts of
# conf/model/ (the paper gives none); validation once per epoch of 64 steps, as every run.
# Cost here: docs/sweeps.md, "Paper presets". A slice: python -m bench +experiment=paper_minimal trainer.max_steps=1000
#   python -m bench -m +experiment=paper_minimal seed=0,1,2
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
  error_power: 1

report:
  contrasts: ["* / copy-last"]

optim:
  lr: 0.001

trainer:
  max_steps: 100000
  max_epochs: null

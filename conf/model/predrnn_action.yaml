# PredRNN-V2 conditioned on the action as its authors do for BAIR (thuml/predrnn-pytorch,
# action_cond_predrnn_v2): the action tiled to planes, encoded by two convolutions, multiplying the
# hidden state's convolution in every cell before the gates. Everything else is model/predrnn.yaml.
defaults:
  - predrnn
  - _self_

action: multiply
hidden_sizes: [7, 7, 7, 7]   # the action's convolutions cost parameters: 7 wide keeps it at the budget

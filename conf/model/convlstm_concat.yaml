# The ConvLSTM baseline with the action tiled and concatenated to every layer's input: the
# "does the action help" question asked of a second architecture (model_comparison).
defaults:
  - convlstm
  - _self_

action: concat

# PredNet with the action tiled and concatenated to every ConvLSTM input.
defaults:
  - prednet
  - _self_

_target_: models.concat_prednet.ConcatPredNet

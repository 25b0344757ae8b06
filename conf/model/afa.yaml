# AFA-PredNet (Zhong et al. 2018): PredNet with num_gu generative units per layer, weighted by
# an MLP of the action. Everything not set here is PredNet's (model/prednet.yaml).
defaults:
  - prednet
  - _self_

_target_: models.afa_prednet.AFAPredNet
num_gu: 2         # generative units (ConvLSTMs) per layer; the paper shows 2
mlp_hidden: 4     # hidden units of the action MLP (paper: 4)
gate: softmax     # softmax | sigmoid | linear

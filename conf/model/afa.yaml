# AFA-PredNet (Zhong et al. 2018): PredNet with num_gu generative units per layer, weighted by
# an MLP of the action. Everything not set here is PredNet's (model/prednet.yaml).
defaults:
  - prednet
  - _self_

_target_: models.afa_prednet.AFAPredNet
r_stack_sizes: [16, 16]   # per unit; 2 units of 16 have as many parameters as prednet's 24 (97.5k vs 95.8k)
num_gu: 2         # generative units (ConvLSTMs) per layer; the paper shows 2
mlp_hidden: 4     # hidden units of the action MLP (paper: 4)
gate: softmax     # softmax | sigmoid | linear

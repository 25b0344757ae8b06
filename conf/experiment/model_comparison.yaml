# @package _global_
# All models on the same world and seeds, 0-4 (50 jobs): does the action help, and how much?
# The action enters PredNet two ways (afa, concat), the ConvLSTM one (convlstm_concat), PredRNN-V2
# its authors' way (predrnn_action) and SimVP this project's (simvp_action), each next to its
# action-blind self (prednet, convlstm, predrnn, simvp); copy-last is the zero line. AFA against the
# two modern action-conditioned backbones asks whether its gate beats theirs.
#   python -m bench +experiment=model_comparison   (a multirun by itself; data=linetracer for the robot)
# Each model keeps its own defaults (conf/model/) and all get the same training budget (trainer.*);
# each stops early on its own plateau of val/loss (train.patience, train.min_delta).
# Five seeds: the report's contrasts are paired by seed, and with 3 an exact sign-flip test cannot
# go below p = 0.25 (0.0625 with 5).
report:
  contrasts:   # the action's effect in each architecture, and every model against copy-last (bench.report)
    - afa / prednet
    - concat / prednet
    - convlstm_concat / convlstm
    - predrnn_action / predrnn
    - simvp_action / simvp
    - afa / predrnn_action
    - afa / simvp_action
    - "* / copy-last"

trainer:
  max_epochs: 400   # a ceiling: early stopping ends each run on its plateau (PredRNN-V2 with the action, seed 0, was still improving at epoch 200)

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: prednet,afa,concat,convlstm,convlstm_concat,predrnn,predrnn_action,simvp,simvp_action,copylast
      seed: 0,1,2,3,4

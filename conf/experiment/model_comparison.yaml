# @package _global_
# All models on the same world and seeds, 0-4 (30 jobs): does the action help, and how much?
# The action enters PredNet two ways (afa, concat) and the ConvLSTM one (convlstm_concat), each
# next to its action-blind self (prednet, convlstm); copy-last is the zero line.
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
    - "* / copy-last"

trainer:
  max_epochs: 200   # a ceiling: early stopping ends each run on its plateau (afa, minimal world, seed 0: epoch 53)

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: prednet,afa,concat,convlstm,convlstm_concat,copylast
      seed: 0,1,2,3,4

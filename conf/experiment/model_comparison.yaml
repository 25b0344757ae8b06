# @package _global_
# All models on the same world and seeds, 0-2 (18 jobs): does the action help, and how much?
# The action enters PredNet two ways (afa, concat) and the ConvLSTM one (convlstm_concat), each
# next to its action-blind self (prednet, convlstm); copy-last is the zero line.
#   python -m bench +experiment=model_comparison   (a multirun by itself; data=linetracer for the robot)
# Each model keeps its own defaults (conf/model/) and all get the same training steps (trainer.*).
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: prednet,afa,concat,convlstm,convlstm_concat,copylast
      seed: 0,1,2

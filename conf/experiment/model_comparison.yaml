# @package _global_
# All five models on the same world and seeds, 0-2 (15 jobs): does the action help, and how much?
#   python -m bench +experiment=model_comparison   (a multirun by itself; data=linetracer for the robot)
# Each model keeps its own defaults (conf/model/); copy-last is the zero line.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model: prednet,afa,concat,convlstm,copylast
      seed: 0,1,2

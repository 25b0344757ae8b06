# @package _global_
# The GU ablation at matched size: AFA-PredNet with 1, 2, 4 and 8 generative units per layer, each
# unit's R channels scaled so every configuration has about as many parameters as the default
# num_gu=2 (97,533 on 8 x 12): 24 channels for 1 unit (95,803, -1.8%), 16 for 2, 10 for 4 (94,395,
# -3.2%), 6 for 8 (91,582, -6.1%). gu_ablation adds whole units of 16 channels instead, so there
# the unit count and the parameter count grow together; this form varies the units alone.
#   python -m bench +experiment=gu_ablation_matched hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - override /model: afa

unit_channels: {'1': 24, '2': 16, '4': 10, '8': 6}   # R channels per unit, by num_gu; another num_gu needs its entry

model:
  r_stack_sizes: ["${oc.select:'unit_channels.${model.num_gu}'}", "${oc.select:'unit_channels.${model.num_gu}'}"]

report:
  contrasts:   # every unit count against the paper's two (bench.report), and against copy-last
    - num_gu=1 / num_gu=2
    - num_gu=4 / num_gu=2
    - num_gu=8 / num_gu=2
    - "* / copy-last"

trainer:
  max_epochs: 400   # a ceiling, model_comparison's: early stopping ends each run on its plateau (afa, minimal world, seed 0: epoch 125)

hydra:
  mode: MULTIRUN
  sweeper:
    params:
      model.num_gu: 1,2,4,8
      seed: 0,1,2,3,4

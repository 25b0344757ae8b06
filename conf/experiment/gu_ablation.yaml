# @package _global_
# The daily ablation: AFA-PredNet with 1, 2, 4 and 8 generative units per layer, seeds 0-4 (20 jobs).
#   python -m bench +experiment=gu_ablation            (a multirun by itself: no -m needed)
#   ... hydra/launcher=joblib hydra.launcher.n_jobs=2  (two jobs at a time)
# Command-line overrides apply to every job (e.g. trainer.max_epochs=5); a swept key given on the
# command line (model.num_gu=2,4) replaces the list below. The report goes to reports/<sweep id>/.
defaults:
  - override /model: afa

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

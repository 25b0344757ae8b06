# bench: `python -m bench model=afa data=minimal`. Groups are overridden by name (model=prednet),
# keys by path (model.num_gu=4, trainer.max_epochs=5). docs/contract.md lists every key.
defaults:
  - data: minimal
  - model: afa
  - trainer: default
  - optim: adam
  - train: default
  - eval: default
  - tracking: local
  - _self_
  - experiment: null   # a preset from conf/experiment/: +experiment=NAME or experiment=NAME

seed: 0        # data generation, initialisation and shuffling
force: false   # rerun a configuration that already has a FINISHED run
reuse: same_code   # same_code: skip to (or resume) only a run of this code_version; any_code: any earlier run
threads: null  # torch threads per run; null leaves torch's default (all cores)
checkpoint_dir: checkpoints   # last/best checkpoints per config_hash; a killed run resumes from here
tracking:   # besides the group's uri and experiment (conf/tracking/)
  log_figures: true   # curves/error_curves.png, frames/predictions.png, frames/units.png
  log_model: true     # the MLflow model that bench.evaluate, bench.control and the UI's model page load
report:
  # The contrasts a sweep's report scores, paired by seed (bench.report): 'A / B' names two
  # configurations or parts of their names ('afa / prednet', 'num_gu=4 / num_gu=2', '* / copy-last').
  # null: every configuration against copy-last, then every pair. Presets declare theirs.
  contrasts: null

hydra:
  callbacks:
    sweep:   # a multirun (-m) gets one MLflow parent run and ends with its report (bench/sweep.py)
      _target_: bench.sweep.SweepCallback
      reports_dir: reports

# bench: `python -m bench model=afa data=minimal`. Groups are overridden by name (model=prednet),
# keys by path (model.num_gu=4, trainer.max_epochs=5). SPEC.md lists every key.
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
threads: null  # torch threads per run; null leaves torch's default (all cores)
checkpoint_dir: checkpoints   # last/best checkpoints per config_hash; a killed run resumes from here

hydra:
  callbacks:
    sweep:   # a multirun (-m) gets one MLflow parent run and ends with its report (bench/sweep.py)
      _target_: bench.sweep.SweepCallback
      reports_dir: reports

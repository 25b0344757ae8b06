# @package _global_
# Does the better predictor plan better? model_comparison (every model, seeds 0-4, each to a
# plateau), then after each job its run's model plans on held-out episodes (python -m bench.control,
# conf/plan/cem.yaml), beside random actions and the world's simulator on the same episodes. The
# report shows control/success beside test/mse and scores the contrasts on it as paired differences.
#   python -m bench +experiment=control_comparison hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - model_comparison

hydra:
  callbacks:
    control:
      _target_: bench.control.loop.ControlEachJob
      overrides: []   # plan.KEY=VALUE, e.g. hydra.callbacks.control.overrides="['plan.episodes=100']"

# Passed to lightning.Trainer. Every Trainer argument is a key, at Lightning's own default
# (`lightning`, registered from Trainer's signature by src/bench/config/trainer_args.py), so any of them is
# overridden as trainer.NAME=value (trainer.max_steps=100, trainer.precision=bf16-mixed). The
# harness's own values follow. Keys left at Lightning's default do not enter config_hash.
defaults:
  - lightning
  - _self_

_target_: lightning.Trainer
max_epochs: 8
accelerator: cpu
devices: 1
deterministic: true
log_every_n_steps: 10
enable_checkpointing: true
enable_model_summary: false
enable_progress_bar: null   # null: a bar on a terminal, one line per epoch in a log file or pipe

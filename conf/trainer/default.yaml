# Passed to lightning.Trainer; any Trainer argument can be overridden as trainer.NAME=value.
_target_: lightning.Trainer
max_epochs: 8
accelerator: cpu
devices: 1
deterministic: true
log_every_n_steps: 10
enable_checkpointing: true
enable_model_summary: false

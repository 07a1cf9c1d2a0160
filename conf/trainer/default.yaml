# Passed straight to lightning's Trainer: any Trainer argument can be overridden (trainer.max_steps=5).
defaults:
  - trainer_schema
  - _self_

_target_: pytorch_lightning.Trainer
default_root_dir: ${paths.output_dir}
accelerator: auto
devices: 1
precision: 32-true
max_epochs: 240
check_val_every_n_epoch: 1
log_every_n_steps: 10
# true (or warn): PyTorch's deterministic kernels; on a GPU mtc.models.deterministic stands in for the
# three that have none (README, "Sweeps, reports, logging and many GPUs").
deterministic: false
num_sanity_val_steps: 0

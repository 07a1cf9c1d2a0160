# @package _global_
# The paper's recipe on a CPU budget: same optimiser and decay, 40 epochs with the steps at the same
# fractions of training (160/240, 210/240).
defaults:
  - paper
  - _self_
recipe:
  name: synthetic_small
  optimizer:
    lr: 2.0e-3
  scheduler:
    milestones: [27, 35]
trainer:
  max_epochs: 40
  check_val_every_n_epoch: 10

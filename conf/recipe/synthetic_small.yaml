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
data:
  # Images at half size (short side 120 instead of 240; the paper's [480, 600] range scaled the same
  # way): DeepLabV3+ at output stride 8 costs ~1.6 s per training step of 8 such images on 2 cores,
  # 4x less than at full size. The resize is folded into K, so points and pixels still agree exactly.
  augmentation:
    short_side_range: [108, 132]
  eval_short_side: 120
trainer:
  max_epochs: 40
  check_val_every_n_epoch: 10

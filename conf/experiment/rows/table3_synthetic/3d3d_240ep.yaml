# @package _global_
# Table 3 row "3d3d_240ep": VoteNet + the Refiner (3D->3D), synthetic_small's full 40 epochs.
defaults:
  - override /cascade: 3d3d
trainer:
  max_epochs: 40
recipe:
  scheduler:
    milestones: [27, 35]
table:
  row: 3d3d_240ep

# @package _global_
# Table 3 row "3d3d_240ep": VoteNet + the Refiner (3D->3D), 240 epochs.
defaults:
  - override /cascade: 3d3d
trainer:
  max_epochs: 240
recipe:
  scheduler:
    milestones: [160, 210]
table:
  row: 3d3d_240ep

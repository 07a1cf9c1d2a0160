# @package _global_
# Table 3 row "votenet_180ep": VoteNet alone for 180 epochs (the original VoteNet length), the
# learning-rate steps at the recipe's fractions of training (160/240, 210/240).
defaults:
  - override /cascade: 3d
trainer:
  max_epochs: 180
recipe:
  scheduler:
    milestones: [120, 158]
table:
  row: votenet_180ep

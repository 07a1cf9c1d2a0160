# @package _global_
# Table 3 row "votenet_240ep": VoteNet alone with synthetic_small's full 40 epochs (the paper's
# 240).
defaults:
  - override /cascade: 3d
trainer:
  max_epochs: 40
recipe:
  scheduler:
    milestones: [27, 35]
table:
  row: votenet_240ep

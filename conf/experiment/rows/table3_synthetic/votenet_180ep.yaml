# @package _global_
# Table 3 row "votenet_180ep": VoteNet alone, the short schedule: 3/4 of synthetic_small's 40
# epochs (as 180 is of 240), steps at the same fractions.
defaults:
  - override /cascade: 3d
trainer:
  max_epochs: 30
recipe:
  scheduler:
    milestones: [20, 26]
table:
  row: votenet_180ep

# @package _global_
# Table 3 row "votenet_240ep": VoteNet alone with the paper's 240-epoch recipe.
defaults:
  - override /cascade: 3d
trainer:
  max_epochs: 240
recipe:
  scheduler:
    milestones: [160, 210]
table:
  row: votenet_240ep

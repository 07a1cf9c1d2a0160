# @package _global_
# Table 2 rows "train dl3": one training fusing the dl3 head's predictions; evaluated fusing dl3 (the
# base evaluation) and, without retraining, the ensemble dl3+aux (variant "dl3+aux").
defaults:
  - override /cascade: 3d2d3d
refiner:
  fusion_train: dl3
  fusion_test: dl3
table:
  row: dl3
  base: dl3
eval:
  variants:
    dl3+aux: [refiner.fusion_test=dl3+aux]

# @package _global_
# Table 2 rows "train aux": one training fusing the aux head's predictions; evaluated fusing dl3 (the
# base evaluation) and, without retraining, the ensemble dl3+aux (variant "dl3+aux").
defaults:
  - override /cascade: 3d2d3d
refiner:
  fusion_train: aux
  fusion_test: dl3
table:
  row: aux
  base: dl3
eval:
  variants:
    dl3+aux: [refiner.fusion_test=dl3+aux]

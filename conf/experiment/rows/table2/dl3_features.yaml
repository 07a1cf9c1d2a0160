# @package _global_
# Table 2 row 2 (train dl3_features, test dl3_features): the 128-dim DeepLabV3+ features fused, no 2D
# supervision of what is fused.
defaults:
  - override /cascade: 3d2d3d
refiner:
  fusion_train: dl3_features
  fusion_test: dl3_features
table:
  row: dl3_features
  base: dl3_features

# @package _global_
# Table 2 row 2 (train dl3_features, test dl3_features): the 128-dim DeepLabV3+ features fused
# "without 2D supervision" (§4.2; its 2D mIoU is "-"): Seg3Dto2D's Eq. 3 loss is weighted 0, so
# its network learns only through the features the Refiner fuses. Row 3 "adds 2D supervision".
defaults:
  - override /cascade: 3d2d3d
seg3dto2d:
  loss:
    weight: 0.0
refiner:
  fusion_train: dl3_features
  fusion_test: dl3_features
table:
  row: dl3_features
  base: dl3_features

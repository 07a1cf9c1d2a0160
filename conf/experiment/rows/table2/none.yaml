# @package _global_
# Table 2 row 1 (train none, test none): the two-stage 3D-only baseline, nothing fused.
defaults:
  - override /cascade: 3d3d
table:
  row: none
  base: none

# @package _global_
# Table 1 row "3d2d3d".
defaults:
  - override /cascade: 3d2d3d
table:
  row: 3d2d3d

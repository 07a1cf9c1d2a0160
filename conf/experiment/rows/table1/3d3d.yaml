# @package _global_
# Table 1 row "3d3d".
defaults:
  - override /cascade: 3d3d
table:
  row: 3d3d

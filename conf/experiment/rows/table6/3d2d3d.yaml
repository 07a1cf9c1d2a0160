# @package _global_
# Table 6 row "3d2d3d": no Painter, one pass.
defaults:
  - override /cascade: 3d2d3d
table:
  row: 3d2d3d

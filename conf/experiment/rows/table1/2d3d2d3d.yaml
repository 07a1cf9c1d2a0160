# @package _global_
# Table 1 rows "2d3d2d3d" and "2d3d_x3": one training (2d3d_x3 trains exactly as 2d3d2d3d), evaluated
# with one pass and, as the variant 2d3d_x3, with two: (2D->3D) x 3 (conf/cascade/2d3d_x3.yaml).
defaults:
  - override /cascade: 2d3d2d3d
table:
  row: 2d3d2d3d
eval:
  variants:
    2d3d_x3: [cascade.recursions=2, cascade.name=2d3d_x3]

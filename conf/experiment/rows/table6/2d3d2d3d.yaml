# @package _global_
# Table 6 rows "2d3d2d3d", "2d3d2d3d2d3d", "2d3d2d3d2d3d2d3d": one training of the painted cascade,
# evaluated with 1 pass and, on the same weights, with 2 and 3 recursive passes (§3.5).
defaults:
  - override /cascade: 2d3d2d3d
table:
  row: 2d3d2d3d
eval:
  variants:
    2d3d2d3d2d3d: [cascade.recursions=2]
    2d3d2d3d2d3d2d3d: [cascade.recursions=3]

# @package _global_
# 2D->3D->2D->3D applied recursively (Table 7, "x3"): the same weights, three passes at evaluation,
# each repainting the points with the previous pass's Seg3Dto2D predictions; the refined boxes of
# the three passes are ensembled. Trains exactly as 2d3d2d3d (one pass).
defaults:
  - 2d3d2d3d
  - _self_
cascade:
  name: 2d3d_x3
  recursions: 3

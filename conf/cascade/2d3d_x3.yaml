# @package _global_
# Table 1's "(2D->3D) x 3": 2D->3D->2D->3D->2D->3D, the pipeline "applied once more" (§4.1; Table 6's
# third row). The same weights, two passes at evaluation: the second repaints the points with the
# first pass's Seg3Dto2D predictions (its 2D) and runs Proposer (3D), Seg3Dto2D and Refiner again,
# adding one 2D->3D to the chain; the refined boxes of both passes are ensembled. Each further pass
# adds another (cascade.recursions=3: Table 6's last row, (2D->3D) x 4). Trains exactly as 2d3d2d3d
# (one pass).
defaults:
  - 2d3d2d3d
  - _self_
cascade:
  name: 2d3d_x3
  recursions: 2

# @package _global_
# Benchmark rows "2d3d2d3d" and "2d3d_x3": one training, evaluated with one pass and, as the variant
# 2d3d_x3, with two, (2D->3D) x 3 (as Table 1's, rows/table1/2d3d2d3d.yaml).
defaults:
  - /experiment/rows/table1/2d3d2d3d@_global_

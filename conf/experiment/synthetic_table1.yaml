# @package _global_
# Table 1: the four cascades 3d3d, 3d2d3d, 2d3d2d3d, 2d3d_x3 (AP@0.25/0.50/0.75, mAP).
# Three trainings: 2d3d_x3 trains exactly as 2d3d2d3d, so it is that job's variant 2d3d_x3
# (2 passes on the same weights: (2D->3D) x 3) - rows/table1/2d3d2d3d.yaml.
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table1   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
  - _self_
table:
  name: table1
hydra:
  sweeper:
    params:
      +experiment/rows/table1@_global_: 3d3d,3d2d3d,2d3d2d3d

# @package _global_
# Table 5: 3D-to-2D fusion on (fuse) / off (drop: Seg3Dto2D on RGB-D alone, 4 input
# channels) in 3D->2D->3D; rows named by seg3dto2d.fusion.mode (fuse = "with", drop = "without").
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table5   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
  - override /cascade: 3d2d3d
  - _self_
table:
  name: table5
  row: ${seg3dto2d.fusion.mode}
hydra:
  sweeper:
    params:
      seg3dto2d.fusion.mode: fuse,drop

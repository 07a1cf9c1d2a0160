# @package _global_
# Table 5: 3D-to-2D fusion on (fuse) / off (drop: Seg3Dto2D on RGB-D alone, 4 input
# channels) in 3D->2D->3D; rows named by seg3dto2d.fusion.mode (fuse = "with", drop = "without").
# On real SUN RGB-D with the paper's settings (base/paper.yaml; give data.root=PATH).
#   mtc-train -m experiment=paper_table5   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/paper
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - override /cascade: 3d2d3d
  - _self_
table:
  name: table5
  row: ${seg3dto2d.fusion.mode}
hydra:
  sweeper:
    params:
      seg3dto2d.fusion.mode: fuse,drop

# @package _global_
# Table 6: recursion. Two trainings: 3d2d3d, and the painted 2d3d2d3d evaluated with 1 pass and, as
# its variants 2d3d2d3d2d3d / 2d3d2d3d2d3d2d3d, 2 and 3 recursive passes - rows/table6/.
# On real SUN RGB-D with the paper's settings (base/paper.yaml; give data.root=PATH).
#   mtc-train -m experiment=paper_table6   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/paper
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - _self_
table:
  name: table6
hydra:
  sweeper:
    params:
      +experiment/rows/table6@_global_: 3d2d3d,2d3d2d3d

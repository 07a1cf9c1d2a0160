# @package _global_
# Table 8: the first 2D network's backbone (painter/backbone=resnet18|50|101) in 2D->3D->2D->3D,
# the supplement's "larger initial 2D backbones" table (the seventh table of the paper's source; Table 8
# as paper_results.yaml names it),
# each evaluated with 1, 2 and 3 passes (base recursions_1; variants recursions_2, recursions_3).
# Deviation: the paper trains the cascade on ResNet18 paint and swaps the Painter at inference;
# here each job trains its cascade on its own Painter's paint (README.md, "Table 8").
# On real SUN RGB-D with the paper's settings (base/paper.yaml; give data.root=PATH).
#   mtc-train -m experiment=paper_table8   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/paper
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - override /cascade: 2d3d2d3d
  - _self_
table:
  name: table8
  row: resnet${painter.network.backbone.depth}
  base: recursions_1
eval:
  variants:
    recursions_2: [cascade.recursions=2]
    recursions_3: [cascade.recursions=3]
hydra:
  sweeper:
    params:
      painter/backbone: resnet18,resnet50,resnet101

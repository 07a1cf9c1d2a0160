# @package _global_
# Table 8: the first 2D network's backbone (painter/backbone=resnet18|50|101) in 2D->3D->2D->3D,
# the supplement's "larger initial 2D backbones" table (the seventh table of the paper's source; Table 8
# as paper_results.yaml names it),
# each evaluated with 1, 2 and 3 passes (base recursions_1; variants recursions_2, recursions_3).
# Deviation: the paper trains the cascade on ResNet18 paint and swaps the Painter at inference;
# here each job trains its cascade on its own Painter's paint (README.md, "Table 8").
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table8   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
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

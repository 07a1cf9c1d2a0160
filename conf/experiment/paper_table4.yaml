# @package _global_
# Table 4: points per RoI at inference (512 in training), for 3d3d and 3d2d3d: two trainings, each
# evaluated with 512 (the base evaluation) and, on the same weights, 1024, 2048 and 4096 points. The
# same n is drawn per proposal for the 3D-to-2D fusion map (Eq. 1, also 512 in training): the paper's
# 2D mIoU moves with the points too. (3d3d has no fusion map; the second key is unused there.)
# On real SUN RGB-D with the paper's settings (base/paper.yaml; give data.root=PATH).
#   mtc-train -m experiment=paper_table4   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/paper
  - _self_
table:
  name: table4
  row: ${cascade.name}
  base: "512"
eval:
  variants:
    "1024": [refiner.eval_points_per_roi=1024, seg3dto2d.fusion.eval_points_per_proposal=1024]
    "2048": [refiner.eval_points_per_roi=2048, seg3dto2d.fusion.eval_points_per_proposal=2048]
    "4096": [refiner.eval_points_per_roi=4096, seg3dto2d.fusion.eval_points_per_proposal=4096]
hydra:
  sweeper:
    params:
      cascade: 3d3d,3d2d3d

# @package _global_
# Table 4: points per RoI at inference, for 3d3d and 3d2d3d: two trainings (the small Refiner trains
# with 128 points per RoI, the fusion map with 512 per proposal: the base evaluation "train"), each
# evaluated on the same weights with the paper's 512, 1024, 2048 and 4096 points per RoI and per
# proposal of the fusion map (Eq. 1). (3d3d has no fusion map; the second key is unused there.)
# On the synthetic rooms, on a CPU (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_table4   (one training per row, 3 evaluations;
#   add protocol=paper for the paper's 5 trainings x 5 evaluations)
defaults:
  - base/synthetic
  - _self_
table:
  name: table4
  row: ${cascade.name}
  base: train
eval:
  variants:
    "512": [refiner.eval_points_per_roi=512, seg3dto2d.fusion.eval_points_per_proposal=512]
    "1024": [refiner.eval_points_per_roi=1024, seg3dto2d.fusion.eval_points_per_proposal=1024]
    "2048": [refiner.eval_points_per_roi=2048, seg3dto2d.fusion.eval_points_per_proposal=2048]
    "4096": [refiner.eval_points_per_roi=4096, seg3dto2d.fusion.eval_points_per_proposal=4096]
hydra:
  sweeper:
    params:
      cascade: 3d3d,3d2d3d

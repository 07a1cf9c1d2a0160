# @package _global_
# 3D->2D->3D (Table 1, "Ours (3D->2D->3D)"): proposals -> Seg3Dto2D fed with them (3D-to-2D fusion) ->
# the Refiner fed with its predictions (2D-to-3D fusion: refiner.fusion_train / fusion_test, Table 2).
cascade:
  name: 3d2d3d
  stages: [proposer, seg3dto2d, refiner]
refiner:
  segmentation_stage: seg3dto2d

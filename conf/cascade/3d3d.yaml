# @package _global_
# The two-stage 3D-only baseline (Table 3, "Ours (3D->3D)"): VoteNet proposals refined by the Refiner
# on the points' geometric features alone.
cascade:
  name: 3d3d
  stages: [proposer, refiner]
refiner:
  segmentation_stage: null

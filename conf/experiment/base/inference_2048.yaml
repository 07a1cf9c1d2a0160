# @package _global_
# Evaluation with 2048 points per RoI (the Refiner) and per proposal (the 3D-to-2D fusion map, Eq. 1)
# after training with 512: what the paper's Tables 1, 5, 6 and 8 report. Their 3D->2D->3D rows repeat
# Table 4's 2048-point row (51.03 2D mIoU, 31.46 mAP; 512 points give 50.84 / 31.09), and Table 1's
# 3d3d mean, 29.4, is Table 4's 2048-point 29.43 (512: 29.31). Tables 2 and 3, and Table 4's base
# evaluation, use the 512 they train with (31.09 and 29.31 there).
refiner:
  eval_points_per_roi: 2048
seg3dto2d:
  fusion:
    eval_points_per_proposal: 2048

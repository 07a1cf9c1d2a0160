# @package _global_
# The paper's central claims (issue 6 §5, issue 8 §2) at the 40-epoch CPU recipe of docs/results.md,
# over three training seeds: 3d3d beats 3d (refinement helps), 3d2d3d beats 3d3d (2D helps) and
# 2d3d2d3d beats 3d2d3d (PointPainting helps; its 2d3d_x3 variant: recursion), on mAP.
# The default synthetic rooms (200 train / 50 val), the main job's networks (votenet_small,
# pointnet_small, DeepLabV3+ R18 at output stride 16: the small preset) and recipe_small's 1000 steps
# of batch 8; each training evaluated with the paper's 5 point-sampling seeds: on 50 validation rooms
# one pass of a model differs from the next by ~0.5 mAP (std; 3d2d3d seed 0: 14.8-16.0 over 6 seeds).
#   mtc-train -m experiment=synthetic_claims                   12 trainings (3d, 3d3d, 3d2d3d, 2d3d2d3d x seeds 0-2)
#   mtc-train -m experiment=synthetic_claims +experiment/rows/benchmark@_global_=3d,3d3d   the first claim only
#   mtc-report outputs/train/multiruns/<time>
#   mtc-train -m experiment=synthetic_claims +experiment/rows/benchmark@_global_=2d3d2d3d painter.cross_fit_folds=2
#       the 2d3d2d3d rows with cross-fitted painting (not in the paper; +2 fold Painters per training)
#   mtc-train experiment=synthetic_claims cascade=2d3d seed=S      one training of PointPainting + VoteNet (docs/results.md, paint quality)
# On the 2-core CPU of the development machines, three 1-thread jobs side by side (2026-12-14): 20 min a
# training of 3d, 42 of 3d3d, 98 of 3d2d3d; two side by side (2026-12-17): 100 of 2d3d2d3d (its Painter
# 36, the cascade 64). Results: docs/results.md.
defaults:
  - base/synthetic
  - override /painter: deeplab_small
  - override /seg3dto2d: deeplab_small
  - _self_
eval:
  seeds: [0, 1, 2, 3, 4]
  train_split: true   # the train side of Table 2's gap (mtc-report), on the training scenes
table:
  name: table1
hydra:
  sweeper:
    params:
      +experiment/rows/benchmark@_global_: 3d,3d3d,3d2d3d,2d3d2d3d
      seed: 0,1,2

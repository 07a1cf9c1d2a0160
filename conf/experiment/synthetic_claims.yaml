# @package _global_
# The paper's two central claims (issue 6 §5) at the 40-epoch CPU recipe of docs/results.md, over
# three training seeds: 3d3d beats 3d (refinement helps) and 3d2d3d beats 3d3d (2D helps), on mAP.
# The default synthetic rooms (200 train / 50 val), base/synthetic's networks and recipe_small's
# 1000 steps of batch 8; each training evaluated with 3 point-sampling seeds.
#   mtc-train -m experiment=synthetic_claims                   9 trainings (3d, 3d3d, 3d2d3d x seeds 0-2)
#   mtc-train -m experiment=synthetic_claims +experiment/rows/benchmark@_global_=3d,3d3d   the first claim only
#   mtc-report outputs/train/multiruns/<time>
# On the 2-core CPU of the development machines one training takes ~14 min (3d), ~17 min (3d3d) and
# ~1.5 h (3d2d3d: DeepLabV3+ at output stride 8 on 120-pixel images) with 2 threads.
defaults:
  - base/synthetic
  - _self_
table:
  name: table1
hydra:
  sweeper:
    params:
      +experiment/rows/benchmark@_global_: 3d,3d3d,3d2d3d
      seed: 0,1,2

# @package _global_
# The synthetic benchmark (README, "Synthetic benchmark"): every cascade of the paper -- 3d, 3d3d,
# 3d2d3d, 2d3d2d3d and 2d3d_x3 (the 2d3d2d3d training's variant with two passes, (2D->3D) x 3) -- over
# three training seeds, each evaluated with 3 point-sampling seeds, on a synthetic set five times the
# default (1000 train / 250 val rooms), so that the differences between cascades can be told apart
# from the spread between seeds. CPU-sized networks and recipe (base/synthetic.yaml).
#   mtc-train -m experiment=synthetic_benchmark          12 trainings (4 cascades x seeds 0, 1, 2)
#   mtc-report outputs/train/multiruns/<time>            the table, next to the paper's Table 1
defaults:
  - base/synthetic
  - _self_
data:
  root: ${paths.data_dir}/synthetic_benchmark/sunrgbd_trainval
  synthesize:
    train: 1000
    val: 250
    seed: 1
eval:
  train_split: true   # the train side of Table 2's gap (mtc-report), on the training scenes
table:
  name: table1
hydra:
  sweeper:
    params:
      +experiment/rows/benchmark@_global_: 3d,3d3d,3d2d3d,2d3d2d3d
      seed: 0,1,2

# @package _global_
# The synthetic benchmark sized for a 2-core CPU (README, "Synthetic benchmark"): the same 12 trainings
# as synthetic_benchmark (3d, 3d3d, 3d2d3d, 2d3d2d3d, with 2d3d_x3 as 2d3d2d3d's two-pass variant,
# over seeds 0, 1, 2), with the main job's networks (deeplab_small: DeepLabV3+ at output stride 16),
# images at 0.4 of the synthetic rooms' size (short side 96) and 300 steps of batch 8 per stage (400
# train rooms x 6 epochs; the Painter of a 2d3d2d3d gets the same). 200 validation rooms, 4x the main
# job's, so that the evaluation of one training is steadier than the spread between trainings. Two
# 1-thread lanes side by side make better use of 2 cores than one 2-thread run (scripts/benchmark_cpu.sh
# runs them, ~2 h on the idle 2-core Zen 3 VM, 1 h 26 min on the Zen 5 one; mtc-report DIR then makes the table):
#   OMP_NUM_THREADS=1 mtc-train -m experiment=synthetic_benchmark_cpu hydra.sweep.dir=DIR
# runs all 12 one after the other instead.
defaults:
  - synthetic_benchmark
  - override /painter: deeplab_small
  - override /seg3dto2d: deeplab_small
  - _self_
data:
  root: ${paths.data_dir}/synthetic_benchmark_cpu/sunrgbd_trainval
  synthesize:
    train: 400
    val: 200
    seed: 1
  num_workers: 1          # the loader is ~50x faster than a step; one worker per lane is plenty
  augmentation:
    short_side_range: [86, 106]   # the paper's [480, 600] scaled to 96-pixel images
  eval_short_side: 96
recipe:
  name: benchmark_cpu
  scheduler:
    milestones: [4, 5]   # x0.1 after 4 and 5 of 6 epochs, near the paper's 160 and 210 of 240
trainer:
  max_epochs: 6
  check_val_every_n_epoch: 6   # validation once, at the end (the evaluation then measures again)
eval:
  pictures: 2
viz:
  num_scenes: 2

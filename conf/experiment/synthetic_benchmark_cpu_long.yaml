# @package _global_
# synthetic_benchmark_cpu at 1000 steps per stage instead of 300: the same 12 trainings, rooms,
# networks and evaluation, 20 epochs of the 400 train rooms (batch 8) with the x0.1 steps after 13
# and 17 (the paper's 160 and 210 of 240). At 300 steps the 2D-fed Refiners are still below their
# own Proposers (docs/results.md, "Why the fused Refiner is below its own Proposer at 300 steps");
# at 1000 that deficit is gone (3d2d3d: +0.5 +- 1.4 mAP over 3 seeds), so this is the CPU benchmark
# nearest the paper's regime. About 2 h 45 min of two 1-thread lanes on the 2-core Zen 5 VM; the
# script resumes where a stopped run left off:
#   scripts/benchmark_cpu.sh outputs/train/multiruns/benchmark_cpu_long synthetic_benchmark_cpu_long
defaults:
  - synthetic_benchmark_cpu
  - _self_
recipe:
  name: benchmark_cpu_long
  scheduler:
    milestones: [13, 17]
trainer:
  max_epochs: 20
  check_val_every_n_epoch: 20   # validation once, at the end, as in synthetic_benchmark_cpu

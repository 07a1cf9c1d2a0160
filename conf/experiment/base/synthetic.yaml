# @package _global_
# What every synthetic_table* preset shares: the procedural rooms, the CPU-sized VoteNet and Refiner
# and the paper's recipe shortened to 40 epochs (recipe=synthetic_small), on the CPU.
defaults:
  - override /data: synthetic
  - override /proposer: votenet_small
  - override /refiner: pointnet_small
  - override /recipe: synthetic_small
  - override /trainer: cpu

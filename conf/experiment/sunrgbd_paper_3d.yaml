# @package _global_
# VoteNet on real SUN RGB-D with the paper's settings (Table 3, "VoteNet, longer training").
#   mtc-train experiment=sunrgbd_paper_3d data.root=/path/to/sunrgbd_trainval
defaults:
  - override /data: sunrgbd
  - override /cascade: 3d
  - override /proposer: votenet
  - override /recipe: paper
  - override /trainer: gpu
eval:
  seeds: [0, 1, 2, 3, 4]

# @package _global_
# VoteNet + the Refiner (3D->3D) on real SUN RGB-D with the paper's settings: Table 1's "3d3d" row
# (29.8 mAP best of 5 trainings, 29.4 mean). One training, 5 evaluation seeds; -m trains 5 seeds.
#   mtc-train experiment=sunrgbd_paper_3d3d data.root=/path/to/sunrgbd_trainval     (docs/sunrgbd.md)
defaults:
  - base/paper                # data=sunrgbd, proposer=votenet, refiner=pointnet, recipe=paper, trainer=gpu
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - rows/table1/3d3d          # cascade=3d3d
  - override /protocol: paper
table:
  name: table1

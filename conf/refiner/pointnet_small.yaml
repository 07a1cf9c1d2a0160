# The Refiner shrunk for CPU training on the synthetic data (with proposer=votenet_small): a quarter of
# the widths and 128 points per RoI. Same architecture, targets and losses. The refined boxes take the
# normalised product of the Refiner's and the Proposer's class probabilities, not the paper's Refiner
# class alone: +0.1 to +2.1 mAP on each of the 18 checkpoints of the two CPU benchmarks on these rooms,
# +0.8 to +2.0 on 200 held-out rooms (docs/results.md, "Which class a refined box takes"; the paper
# presets' pointnet.yaml keeps the paper's).
defaults:
  - pointnet
  - _self_
network:
  point_mlp: [32, 32, 256]
  fc: [128, 128]
  head_channels: 128
points_per_roi: 128
eval_points_per_roi: 128
class_source: product

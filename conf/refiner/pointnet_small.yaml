# The Refiner shrunk for CPU training on the synthetic data (with proposer=votenet_small): a quarter of
# the widths and 128 points per RoI. Same architecture, targets and losses.
defaults:
  - pointnet
  - _self_
network:
  point_mlp: [32, 32, 256]
  fc: [128, 128]
  head_channels: 128
points_per_roi: 128
eval_points_per_roi: 128

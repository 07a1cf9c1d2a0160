# @package _global_
# The Painter alone: the 2D-only DeepLabV3+ baseline of Tables 6 and 8 (46.37 mIoU; the network that paints the points).
cascade:
  name: 2d
  stages: [painter]

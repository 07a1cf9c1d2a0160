# @package _global_
# The Painter alone: the 2D-only DeepLabV3+ baseline of Tables 5 and 7 (the network that paints the points).
cascade:
  name: 2d
  stages: [painter]

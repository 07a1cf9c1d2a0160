# @package painter.network.backbone
# ResNet101 for the Painter (mtc-train painter/backbone=resnet101): conf/backbone/resnet101.yaml on RGB-D.
defaults:
  - /backbone/resnet101@_here_
  - _self_
in_channels: 4

# @package painter.network.backbone
# ResNet50 for the Painter (mtc-train painter/backbone=resnet50): conf/backbone/resnet50.yaml on RGB-D.
defaults:
  - /backbone/resnet50@_here_
  - _self_
in_channels: 4

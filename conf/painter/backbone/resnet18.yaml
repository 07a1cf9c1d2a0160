# @package painter.network.backbone
# ResNet18 for the Painter (mtc-train painter/backbone=resnet18): conf/backbone/resnet18.yaml on RGB-D.
defaults:
  - /backbone/resnet18@_here_
  - _self_
in_channels: 4

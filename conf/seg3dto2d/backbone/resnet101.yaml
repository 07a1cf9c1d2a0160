# @package seg3dto2d.network.backbone
# ResNet101 for Seg3Dto2D (mtc-train seg3dto2d/backbone=resnet101): conf/backbone/resnet101.yaml on
# RGB-D + the 3D-to-2D fusion map.
defaults:
  - /backbone/resnet101@_here_
  - _self_
in_channels: null   # null: 4 + C + 9 = 23 (RGB-D + the fusion map), 4 with seg3dto2d.fusion.mode=drop

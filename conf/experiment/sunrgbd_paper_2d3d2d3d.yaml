# @package _global_
# The full MTC-RCNN, 2D->3D->2D->3D, on real SUN RGB-D with the paper's settings: Table 1's "2d3d2d3d"
# row (32.0 mAP best of 5 trainings, 31.6 mean) and, evaluated on the same weights with 2 passes,
# (2D->3D) x 3, "2d3d_x3" (32.2 / 31.8). The Painter trains first (its own 240-epoch run in <run>/painter/,
# unless painter.ckpt=PATH), paints both splits, then the cascade trains on the painted points. Both
# 2D networks on ImageNet-pretrained ResNet18s (§4.0; torchvision's weights, downloaded once into
# $TORCH_HOME, or ...backbone.pretrained=/path/to/resnet18-f37072fd.pth).
#   mtc-train experiment=sunrgbd_paper_2d3d2d3d data.root=/path/to/sunrgbd_trainval (docs/sunrgbd.md)
defaults:
  - base/paper
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - rows/table1/2d3d2d3d      # cascade=2d3d2d3d + the eval variant 2d3d_x3
  - override /protocol: paper
table:
  name: table1

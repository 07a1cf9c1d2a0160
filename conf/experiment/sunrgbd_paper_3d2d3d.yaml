# @package _global_
# 3D->2D->3D on real SUN RGB-D with the paper's settings: Table 1's "3d2d3d" row (31.8 mAP best of 5
# trainings, 31.5 mean). Seg3Dto2D on an ImageNet-pretrained ResNet18 (§4.0: torchvision's weights,
# downloaded once into $TORCH_HOME, or ...backbone.pretrained=/path/to/resnet18-f37072fd.pth).
#   mtc-train experiment=sunrgbd_paper_3d2d3d data.root=/path/to/sunrgbd_trainval   (docs/sunrgbd.md)
defaults:
  - base/paper
  - base/inference_2048       # evaluated with 2048 points per RoI and proposal (512 in training)
  - rows/table1/3d2d3d        # cascade=3d2d3d: the Refiner fuses Seg3Dto2D (aux in training, dl3+aux at test)
  - override /protocol: paper
table:
  name: table1

# @package _global_
# What every paper_table* and sunrgbd_paper_* preset shares: real SUN RGB-D with the paper's settings
# (full-size VoteNet, DeepLabV3+ at output stride 8 on ImageNet-pretrained ResNets (§4.0) and Refiner,
# the paper's recipe of 240 epochs, one GPU per job). Give the data with data.root=PATH. The 2D weights
# are torchvision's, downloaded once into $TORCH_HOME on first use, or ...backbone.pretrained=/path/to/
# resnet18-f37072fd.pth; ...backbone.pretrained=null trains from random init.
defaults:
  - override /data: sunrgbd
  - override /painter: deeplab
  - override /proposer: votenet
  - override /seg3dto2d: deeplab
  - override /refiner: pointnet
  - override /recipe: paper
  - override /trainer: gpu
painter:
  network:
    backbone:
      pretrained: imagenet
seg3dto2d:
  network:
    backbone:
      pretrained: imagenet

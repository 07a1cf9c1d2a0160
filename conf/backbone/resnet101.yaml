# ResNet101 backbone for the 2D segmentation networks: a larger initial 2D (painting) network
# (supplement: "Larger Initial 2D Backbone").
# Output stride 8 (C4 and C5 dilated instead of subsampled). Instantiable on its own:
#   hydra.utils.instantiate(cfg)  ->  mtc.models.backbones.ResNetBackbone
# pretrained: null      random init; nothing is read or downloaded
#             imagenet  torchvision's IMAGENET1K_V1 weights,
#                       cached at $TORCH_HOME/hub/checkpoints/resnet101-63fe2227.pth
#                       (downloaded once; without network, put the file there or give its path)
#             /path.pth a local state dict (torchvision's, or a backbone saved by mtc)
# in_channels: 4 for RGB-D; C + 13 = 23 for the 3D-to-2D fusion network (RGB-D + the fusion map).
# extra_channel_init: conv1 filters of the channels beyond RGB when weights are loaded: zeros | mean.
_target_: mtc.models.backbones.ResNetBackbone
depth: 101
in_channels: 4
pretrained: null
output_stride: 8
extra_channel_init: zeros
progress: true

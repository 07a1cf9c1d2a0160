"""DeepLabV3+ with an auxiliary FCN head: the 2D segmentation network of MTC-RCNN (paper §3.3, §3.6).

Architecture (as mmsegmentation's ``DepthwiseSeparableASPPHead`` + ``FCNHead``, on a dilated ResNet
from :mod:`mtc.models.backbones`):

* **ASPP** on C5: image pooling (global average -> 1x1 conv), a 1x1 conv and three depthwise-separable
  3x3 convs dilated by the rates (12, 24, 36 at output stride 8; 6, 12, 18 at 16), concatenated and
  fused by a 3x3 conv to ``channels``.
* **Decoder** ("DL3"): C2 projected by a 1x1 conv to ``low_level_channels`` (48), concatenated with
  the ASPP output upsampled to C2's size, then two depthwise-separable 3x3 convs of width ``channels``:
  that map is ``dl3_features`` (stride 4). Dropout (0.1) and a 1x1 classifier give the logits.
* **Aux** head on C4 (mmseg ``FCNHead``, one conv): 3x3 conv to ``aux_channels`` + BN + ReLU,
  dropout 0.1, 1x1 classifier. The paper fuses *these* predictions into the refiner during
  training (§3.4) and supervises them with weight 0.4 (Eq. 3).

Every conv is conv (no bias) + BatchNorm + ReLU; a depthwise-separable conv is a depthwise 3x3 and a
pointwise 1x1, each followed by BN + ReLU (mmseg's ``DepthwiseSeparableConvModule``). Dropout is
``Dropout2d`` (whole channels), as in mmseg's heads. Init as mmseg: convs Kaiming-normal
(fan_out), classifiers normal(0, 0.01).

``channels`` is 128 by default: the paper's Table 2 reads "128-dim features from the DeepLabV3+ head",
which is mmseg's DeepLabV3+-R18 width. (mmseg's R18 config also shrinks the C2 projection to 12 and
the aux head to 64 channels; the defaults here follow the DeepLabV3+ paper, 48, and mmseg's usual
256 -- both are arguments.)

The image pooling branch normalises a 1x1 map, so BatchNorm needs at least 2 images per batch in
training mode (as in mmseg and torchvision's DeepLabV3).

Any input size works: every stride-2 step rounds up (sizes ``ceil(H / s)``), the decoder resizes to
C2's exact size and both heads' logits are resized (bilinear, ``align_corners=False``) to exactly
(H, W) of the input.
"""

from __future__ import annotations

import torch
from torch import nn

from ..checks import whole_number
from ..data.classes import NUM_SEG_CLASSES
from .backbones import ResNetBackbone
from .deterministic import resize_bilinear

DL3_LOGITS = "dl3_logits"
AUX_LOGITS = "aux_logits"
DL3_FEATURES = "dl3_features"
# ASPP rates per output stride (DeepLabV3+ / mmseg: 6, 12, 18 at OS16; doubled at OS8).
ASPP_DILATIONS = {8: (12, 24, 36), 16: (6, 12, 18), 32: (3, 6, 9)}
CLASSIFIER_INIT_STD = 0.01


class ConvBNReLU(nn.Sequential):
    """conv (no bias) + BatchNorm + ReLU; 'same' padding for odd kernels."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 1, dilation: int = 1,
                 groups: int = 1):
        padding = dilation * (kernel_size - 1) // 2
        super().__init__(
            nn.Conv2d(in_channels, out_channels, kernel_size, padding=padding, dilation=dilation, groups=groups,
                      bias=False),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )


class SeparableConvBNReLU(nn.Sequential):
    """Depthwise 3x3 (dilated) + BN + ReLU, then pointwise 1x1 + BN + ReLU."""

    def __init__(self, in_channels: int, out_channels: int, dilation: int = 1):
        super().__init__(
            ConvBNReLU(in_channels, in_channels, 3, dilation=dilation, groups=in_channels),
            ConvBNReLU(in_channels, out_channels, 1),
        )


class ASPP(nn.Module):
    """Atrous spatial pyramid pooling: (B, in_channels, h, w) -> (B, channels, h, w)."""

    def __init__(self, in_channels: int, channels: int, dilations: tuple[int, ...]):
        super().__init__()
        self.image_pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), ConvBNReLU(in_channels, channels, 1))
        self.branches = nn.ModuleList([ConvBNReLU(in_channels, channels, 1)] +
                                      [SeparableConvBNReLU(in_channels, channels, d) for d in dilations])
        self.bottleneck = ConvBNReLU(channels * (len(dilations) + 2), channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = resize_bilinear(self.image_pool(x), x.shape[-2:])
        return self.bottleneck(torch.cat([pooled] + [branch(x) for branch in self.branches], 1))


class Classifier(nn.Sequential):
    """Dropout2d + 1x1 conv to the class logits."""

    def __init__(self, in_channels: int, num_classes: int, dropout: float):
        conv = nn.Conv2d(in_channels, num_classes, 1)
        nn.init.normal_(conv.weight, std=CLASSIFIER_INIT_STD)
        nn.init.zeros_(conv.bias)
        super().__init__(nn.Dropout2d(dropout), conv)


class DeepLabV3Plus(nn.Module):
    """DeepLabV3+ with an auxiliary head.

    Args:
        backbone: a :class:`ResNetBackbone` (its ``in_channels`` is the network's input width).
        num_classes: segmentation classes, background included (11 for SUN RGB-D's 10 + background).
        channels: width of ASPP and of the decoder, i.e. of ``dl3_features`` (128: the paper's reading).
        low_level_channels: width C2 is projected to before the decoder (48).
        aux_channels: width of the auxiliary head's conv (256).
        dropout: dropout rate before both classifiers (0.1, the paper's supplement).
        aspp_dilations: ASPP rates; default from the backbone's output stride (12, 24, 36 at 8).

    ``forward(image)`` takes (B, in_channels, H, W) and returns a dict:

    * ``dl3_logits`` (B, num_classes, H, W) -- the main head, resized to the input;
    * ``aux_logits`` (B, num_classes, H, W) -- the auxiliary head on C4, resized to the input;
    * ``dl3_features`` (B, channels, ceil(H/4), ceil(W/4)) -- the decoder's map before dropout and
      classifier (Table 2's fused features).
    """

    def __init__(self, backbone: ResNetBackbone, num_classes: int = NUM_SEG_CLASSES, channels: int = 128,
                 low_level_channels: int = 48, aux_channels: int = 256, dropout: float = 0.1,
                 aspp_dilations: tuple[int, ...] | None = None):
        super().__init__()
        whole_number(num_classes, "num_classes", 1)
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        self.backbone = backbone
        self.num_classes = num_classes
        self.feature_channels = channels
        if aspp_dilations is None:
            aspp_dilations = ASPP_DILATIONS[backbone.output_stride]
        self.aspp = ASPP(backbone.channels["c5"], channels, tuple(aspp_dilations))
        self.low_level = ConvBNReLU(backbone.channels["c2"], low_level_channels, 1)
        self.decoder = nn.Sequential(SeparableConvBNReLU(channels + low_level_channels, channels),
                                     SeparableConvBNReLU(channels, channels))
        self.dl3_classifier = Classifier(channels, num_classes, dropout)
        self.aux_head = ConvBNReLU(backbone.channels["c4"], aux_channels, 3)
        self.aux_classifier = Classifier(aux_channels, num_classes, dropout)
        for module in self.modules():
            if isinstance(module, ConvBNReLU):
                nn.init.kaiming_normal_(module[0].weight, mode="fan_out", nonlinearity="relu")

    @property
    def in_channels(self) -> int:
        return self.backbone.in_channels

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"image must be (B, {self.in_channels}, H, W) for this DeepLabV3+ "
                             f"(backbone in_channels={self.in_channels}); got shape {tuple(image.shape)}")
        if not torch.isfinite(image).all():
            raise ValueError("image holds NaN or infinite values: the 2D network's input must be finite")
        size = image.shape[-2:]
        stages = self.backbone(image)
        context = self.aspp(stages["c5"])
        low = self.low_level(stages["c2"])
        context = resize_bilinear(context, low.shape[-2:])
        features = self.decoder(torch.cat([context, low], 1))
        dl3 = resize_bilinear(self.dl3_classifier(features), size)
        aux = self.aux_classifier(self.aux_head(stages["c4"]))
        aux = resize_bilinear(aux, size)
        return {DL3_LOGITS: dl3, AUX_LOGITS: aux, DL3_FEATURES: features}


def build_deeplabv3plus(depth: int = 18, in_channels: int = 4, num_classes: int = NUM_SEG_CLASSES,
                        pretrained: str | None = None, output_stride: int = 8,
                        extra_channel_init: str = "zeros", **head_kwargs) -> DeepLabV3Plus:
    """Convenience: a :class:`ResNetBackbone` and a :class:`DeepLabV3Plus` on it in one call."""
    backbone = ResNetBackbone(depth=depth, in_channels=in_channels, pretrained=pretrained,
                              output_stride=output_stride, extra_channel_init=extra_channel_init)
    return DeepLabV3Plus(backbone, num_classes=num_classes, **head_kwargs)

"""The Painter: the 2D-only DeepLabV3+ on RGB-D whose predictions paint the points (paper §3.5).

PointPainting's first 2D network. It sees the batch's ``image`` (B, 4, H, W) -- ImageNet-normalised
RGB and depth -- and nothing of the 3D stages; its class probabilities are written to the painter
cache (:func:`mtc.engine.paint.paint`), and the DataModule gives every sampled point the
probabilities at its pixel, so the Proposer is trained on painted points as in the paper's
supplement ("During training, 2D predictions from a baseline 2D-only ResNet18 DeepLabV3+ is used").

Keys added: ``painter_dl3_logits``, ``painter_aux_logits``, ``painter_dl3_features``
(:mod:`mtc.models.segmenter`).
"""

from __future__ import annotations

import torch

from ..data import batch as keys
from .segmenter import SegmentationStage

RGBD_CHANNELS = 4


class Painter(SegmentationStage):
    NAME = "painter"

    def __init__(self, network, **kwargs):
        if network.in_channels != RGBD_CHANNELS:
            raise ValueError(f"the Painter sees RGB-D only ({RGBD_CHANNELS} channels), but its network takes "
                             f"{network.in_channels}: set painter.network.backbone.in_channels={RGBD_CHANNELS}")
        super().__init__(network, **kwargs)

    def network_input(self, batch: dict) -> torch.Tensor:
        return batch[keys.IMAGE]

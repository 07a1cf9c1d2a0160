"""Seg3Dto2D: the second 2D network, fed with the 3D proposals (paper §3.3, Eq. 1).

Its input is the RGB-D ``image`` (B, 4, H, W) concatenated with the 3D-to-2D fusion map
``F^{3D-to-2D}`` (B, C + 9, H, W) of :mod:`mtc.models.fusion`, built from the proposals an earlier
stage put into the batch (``proposal_boxes``, ``proposal_class_probs``, ``proposal_objectness`` --
the Proposer's keys): C + 13 = 23 channels for SUN RGB-D's 10 classes. The map is differentiable
in the proposals' class distributions and boxes, so this stage's loss trains the Proposer too when
both sit in one cascade (``fusion.gradient=false`` detaches the proposals, a diagnostic of what that
gradient does to the Proposer).

``fusion.mode`` is the switch of Table 5 ("without 3D-to-2D fusion"): ``zeros`` keeps the stage and
its 23 input channels but feeds it RGB-D only (the fusion channels are zero); ``drop`` feeds the 4
RGB-D channels to a network built with ``in_channels: 4``.

Which points are drawn per proposal is random: in training from torch's global generator (seeded by
Lightning's ``seed_everything``), in evaluation from a generator seeded with ``eval_sampling_seed``
at every forward pass, so an evaluation gives the same maps every time it is run on the same batches
(a stream of its own, not the Refiner's, and another in each recursive pass:
:func:`mtc.models.stage.evaluation_generator`).

Keys added: ``seg3dto2d_dl3_logits``, ``seg3dto2d_aux_logits``, ``seg3dto2d_dl3_features``
(:mod:`mtc.models.segmenter`).
"""

from __future__ import annotations

import torch

from ..data import batch as keys
from ..data.classes import NUM_CLASSES
from .fusion import ProposalFusion
from .painter import RGBD_CHANNELS
from .proposer import PROPOSAL_BOXES, PROPOSAL_CLASS_PROBS, PROPOSAL_OBJECTNESS
from .segmenter import SegmentationStage
from .stage import evaluation_generator

PROPOSAL_KEYS = (PROPOSAL_BOXES, PROPOSAL_CLASS_PROBS, PROPOSAL_OBJECTNESS)


class Seg3Dto2D(SegmentationStage):
    """Args (beyond :class:`~mtc.models.segmenter.SegmentationStage`'s):
        fusion: the 3D-to-2D fusion (points per proposal ``n``, mode).
        num_object_classes: C, the length of the proposals' class distributions.
        eval_sampling_seed: seeds the point draws of every evaluation-mode forward pass.
    """

    NAME = "seg3dto2d"

    def __init__(self, network, fusion: ProposalFusion | None = None, num_object_classes: int = NUM_CLASSES,
                 eval_sampling_seed: int = 0, **kwargs):
        fusion = fusion if fusion is not None else ProposalFusion()
        expected = RGBD_CHANNELS + fusion.out_channels(num_object_classes)
        if network.in_channels != expected:
            raise ValueError(
                f"Seg3Dto2D with fusion mode {fusion.mode!r} feeds {expected} channels (RGB-D + "
                f"{expected - RGBD_CHANNELS} fusion channels), but its network takes {network.in_channels}: set "
                f"seg3dto2d.network.backbone.in_channels={expected}")
        super().__init__(network, **kwargs)
        self.fusion = fusion
        self.num_object_classes = int(num_object_classes)
        self.eval_sampling_seed = int(eval_sampling_seed)

    def fusion_map(self, batch: dict) -> torch.Tensor:
        """(B, C + 9, H, W) -- or (B, 0, H, W) with ``mode="drop"`` -- for the batch's proposals."""
        image = batch[keys.IMAGE]
        if self.fusion.mode != "fuse":
            channels = self.fusion.out_channels(self.num_object_classes)
            return image.new_zeros(image.shape[0], channels, *image.shape[-2:])
        missing = [key for key in PROPOSAL_KEYS if key not in batch]
        if missing:
            raise ValueError(f"Seg3Dto2D fuses 3D proposals, but the batch has no {missing}: put a proposer "
                             "stage before it in cascade.stages, or switch the fusion off with "
                             "seg3dto2d.fusion.mode=zeros")
        if batch[PROPOSAL_CLASS_PROBS].shape[-1] != self.num_object_classes:
            raise ValueError(f"Seg3Dto2D expects proposals with {self.num_object_classes} class probabilities, got "
                             f"{batch[PROPOSAL_CLASS_PROBS].shape[-1]}")
        generator = None if self.training else evaluation_generator(self.eval_sampling_seed, "seg3dto2d.fusion", batch)
        return self.fusion.forward_batch(batch, batch, generator).to(image.dtype)

    def network_input(self, batch: dict) -> torch.Tensor:
        return torch.cat([batch[keys.IMAGE], self.fusion_map(batch)], 1)

"""The Proposer stage: VoteNet's 3D proposals (paper §3.2), trainable alone or inside a cascade.

Reads ``points`` (B, N, 4 + P) -- xyz, height and P painted channels -- and, for the loss,
``gt_boxes`` / ``gt_labels`` / ``gt_valid``. Adds:

==========================  ======================  ==============================================
key                         shape                   meaning
==========================  ======================  ==============================================
``proposal_boxes``          (B, K, 7)               decoded boxes (argmax heading bin / size class);
                                                    differentiable in centres and residuals
``proposal_class_probs``    (B, K, C)               class distribution s_i of each proposal
``proposal_objectness``     (B, K)                  P(object) -- the confidence 3D-to-2D fusion uses
``proposer``                dict                    the raw VoteNet outputs the loss needs
==========================  ======================  ==============================================
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data import batch as keys
from ..data.classes import CLASS_NAMES
from .detector import DetectionStage
from .painting import fusion_dropout_mask
from .postprocess import ProposalPostprocess
from .votenet import VoteNet
from .votenet_loss import VoteNetLoss

PROPOSAL_BOXES = "proposal_boxes"
PROPOSAL_CLASS_PROBS = "proposal_class_probs"
PROPOSAL_OBJECTNESS = "proposal_objectness"
RAW = "proposer"


class Proposer(DetectionStage):
    NAME = "proposer"

    """Args:
        network, loss, postprocess: VoteNet, its loss, the NMS of its proposals.
        fusion_dropout: sample-level dropout of the painted channels in training (the supplement's
            dropout "at both 2D->3D junctures"): the paint of that share of each batch's scenes is
            zeroed (:func:`mtc.models.painting.fusion_dropout_mask`). No effect on unpainted points.
    """

    def __init__(self, network: VoteNet, loss: VoteNetLoss, postprocess: ProposalPostprocess,
                 class_names: Sequence[str] = CLASS_NAMES, eval_iou_thresholds: Sequence[float] | None = None,
                 fusion_dropout: float = 0.0):
        super().__init__(postprocess, class_names, eval_iou_thresholds)
        if not 0.0 <= fusion_dropout <= 1.0:
            raise ValueError(f"Proposer: fusion_dropout must be in [0, 1], got {fusion_dropout}")
        self.network = network
        self.loss = loss
        self.fusion_dropout = float(fusion_dropout)

    @property
    def input_feature_dim(self) -> int:
        return self.network.backbone.input_feature_dim

    def forward(self, batch: dict) -> dict:
        points = batch[keys.POINTS]
        expected = 3 + self.input_feature_dim
        if points.shape[-1] != expected:
            raise ValueError(
                f"the Proposer expects points with {expected} channels (xyz + height + painted), got "
                f"{points.shape[-1]}: set proposer.network.backbone.input_feature_dim to {points.shape[-1] - 3}")
        if self.training and self.fusion_dropout > 0 and points.shape[-1] > keys.POINT_BASE_CHANNELS:
            fused = fusion_dropout_mask(points.shape[0], self.fusion_dropout, device=points.device)
            paint = points[..., keys.POINT_BASE_CHANNELS:] * fused[:, None, None].to(points.dtype)
            points = torch.cat([points[..., :keys.POINT_BASE_CHANNELS], paint], -1)
        out = self.network(points)
        return {PROPOSAL_BOXES: out["boxes"], PROPOSAL_CLASS_PROBS: out["class_probs"],
                PROPOSAL_OBJECTNESS: out["objectness"], RAW: out}

    def compute_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.loss(batch[RAW], batch[keys.GT_BOXES], batch[keys.GT_LABELS], batch[keys.GT_VALID])

    def candidates(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return batch[PROPOSAL_BOXES], batch[PROPOSAL_OBJECTNESS], batch[PROPOSAL_CLASS_PROBS]

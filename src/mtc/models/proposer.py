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
from .postprocess import ProposalPostprocess
from .votenet import VoteNet
from .votenet_loss import VoteNetLoss

PROPOSAL_BOXES = "proposal_boxes"
PROPOSAL_CLASS_PROBS = "proposal_class_probs"
PROPOSAL_OBJECTNESS = "proposal_objectness"
RAW = "proposer"
class Proposer(DetectionStage):
    NAME = "proposer"

    def __init__(self, network: VoteNet, loss: VoteNetLoss, postprocess: ProposalPostprocess,
                 class_names: Sequence[str] = CLASS_NAMES, eval_iou_thresholds: Sequence[float] | None = None,
                 **stage_kwargs):
        super().__init__(postprocess, class_names, eval_iou_thresholds, **stage_kwargs)
        self.network = network
        self.loss = loss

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
        out = self.network(points)
        return {PROPOSAL_BOXES: out["boxes"], PROPOSAL_CLASS_PROBS: out["class_probs"],
                PROPOSAL_OBJECTNESS: out["objectness"], RAW: out}

    def compute_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.loss(batch[RAW], batch[keys.GT_BOXES], batch[keys.GT_LABELS], batch[keys.GT_VALID])

    def candidates(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return batch[PROPOSAL_BOXES], batch[PROPOSAL_OBJECTNESS], batch[PROPOSAL_CLASS_PROBS]

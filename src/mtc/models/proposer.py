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
from ..evaluation.metrics import DetectionAP
from .postprocess import ProposalPostprocess
from .stage import Stage
from .votenet import VoteNet
from .votenet_loss import VoteNetLoss

PROPOSAL_BOXES = "proposal_boxes"
PROPOSAL_CLASS_PROBS = "proposal_class_probs"
PROPOSAL_OBJECTNESS = "proposal_objectness"
RAW = "proposer"
# What the loggers get each validation epoch; mtc-eval writes the full per-class table.
HEADLINE_METRICS = ("mAP", "AP@0.25", "AP@0.50", "AP@0.75")


def ground_truth_per_scene(batch: dict) -> list[dict[str, torch.Tensor]]:
    """The batch's padded GT as the per-scene list :func:`mtc.evaluation.evaluate_detections` takes."""
    scenes = []
    for boxes, labels, valid in zip(batch[keys.GT_BOXES], batch[keys.GT_LABELS], batch[keys.GT_VALID]):
        scenes.append({"boxes": boxes[valid].detach().cpu(), "labels": labels[valid].detach().cpu()})
    return scenes


class Proposer(Stage):
    MODALITY = "3d"
    NAME = "proposer"

    def __init__(self, network: VoteNet, loss: VoteNetLoss, postprocess: ProposalPostprocess,
                 class_names: Sequence[str] = CLASS_NAMES, eval_iou_thresholds: Sequence[float] | None = None,
                 **stage_kwargs):
        super().__init__(**stage_kwargs)
        self.network = network
        self.loss = loss
        self.postprocess = postprocess
        self.class_names = tuple(class_names)
        thresholds = {} if eval_iou_thresholds is None else {"iou_thresholds": tuple(eval_iou_thresholds)}
        self.val_detection = DetectionAP(self.class_names, **thresholds)
        self.last_validation = None  # the full DetectionResult of the latest validation epoch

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

    def detections(self, batch: dict) -> list[dict[str, torch.Tensor]]:
        """Per scene: the post-processed boxes, scores and labels of an output batch."""
        return self.postprocess(batch[PROPOSAL_BOXES], batch[PROPOSAL_OBJECTNESS], batch[PROPOSAL_CLASS_PROBS],
                                batch[keys.POINTS])

    def update_metrics(self, batch: dict, split: str) -> None:
        # AP needs NMS over every proposal: measured on the validation split only.
        if split == "val":
            self.val_detection.update(self.detections(batch), ground_truth_per_scene(batch))

    def compute_metrics(self, split: str) -> dict[str, float]:
        if split != "val" or not self.val_detection.update_called:
            return {}
        flat = self.val_detection.compute()
        self.last_validation = self.val_detection.last_result
        self.val_detection.reset()
        # The headline figures go to the loggers; the per-class table comes from mtc-eval.
        return {key: float(flat[key]) for key in HEADLINE_METRICS if key in flat}

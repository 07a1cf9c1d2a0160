"""What the 3D stages (Proposer, Refiner) share: their boxes are detections, measured by AP.

A :class:`DetectionStage` names its scored candidate boxes (:meth:`~DetectionStage.candidates`);
:meth:`~DetectionStage.detections` post-processes them (per-class expansion and NMS,
:class:`mtc.models.postprocess.ProposalPostprocess`) into the per-scene lists the evaluation takes,
and the stage measures validation AP on them (:class:`mtc.evaluation.metrics.DetectionAP`).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data import batch as keys
from ..data.classes import CLASS_NAMES
from ..evaluation.metrics import DetectionAP
from .postprocess import ProposalPostprocess
from .stage import Stage

# What the loggers get each validation epoch; mtc-eval writes the full per-class table.
HEADLINE_METRICS = ("mAP", "AP@0.25", "AP@0.50", "AP@0.75")


def ground_truth_per_scene(batch: dict) -> list[dict[str, torch.Tensor]]:
    """The batch's padded GT as the per-scene list :func:`mtc.evaluation.evaluate_detections` takes."""
    scenes = []
    for boxes, labels, valid in zip(batch[keys.GT_BOXES], batch[keys.GT_LABELS], batch[keys.GT_VALID]):
        scenes.append({"boxes": boxes[valid].detach().cpu(), "labels": labels[valid].detach().cpu()})
    return scenes


class DetectionStage(Stage):
    MODALITY = "3d"

    def __init__(self, postprocess: ProposalPostprocess | None = None, class_names: Sequence[str] = CLASS_NAMES,
                 eval_iou_thresholds: Sequence[float] | None = None):
        super().__init__()
        self.postprocess = postprocess if postprocess is not None else ProposalPostprocess()
        self.class_names = tuple(class_names)
        thresholds = {} if eval_iou_thresholds is None else {"iou_thresholds": tuple(eval_iou_thresholds)}
        self.val_detection = DetectionAP(self.class_names, **thresholds)
        self.last_validation = None  # the full DetectionResult of the latest validation epoch

    def candidates(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(boxes (B, K, 7), scores (B, K), class probabilities (B, K, C)) of an output batch."""
        raise NotImplementedError

    def detections(self, batch: dict) -> list[dict[str, torch.Tensor]]:
        """Per scene: the post-processed boxes, scores and labels of an output batch."""
        boxes, scores, class_probs = self.candidates(batch)
        return self.postprocess(boxes, scores, class_probs, batch[keys.POINTS])

    def update_metrics(self, batch: dict, split: str) -> None:
        # AP needs NMS over every candidate: measured on the validation split only.
        if split == "val":
            self.val_detection.update(self.detections(batch), ground_truth_per_scene(batch), batch[keys.SCENE_ID])

    def compute_metrics(self, split: str) -> dict[str, float]:
        if split != "val" or not self.val_detection.update_called:
            return {}
        flat = self.val_detection.compute()
        self.last_validation = self.val_detection.last_result
        self.val_detection.reset()
        return {key: float(flat[key]) for key in HEADLINE_METRICS if key in flat}

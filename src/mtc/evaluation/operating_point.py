"""A detector's operating point: the score threshold at which its detections, all classes pooled,
reach the best F1 at one IoU threshold -- what the qualitative figures draw by default.

A fixed threshold does not suit every 3D stage: the Proposer's score is objectness x P(class), the
Refiner's P(class) x its IoU estimate (``refiner.score_mode``), whose target ``2 IoU - 0.3`` (Eq. 6)
keeps a correct but loose box (IoU 0.4) at 0.5 before the class probability multiplies it. A Refiner
that is better by AP can then have no box above 0.5 at all, and a figure at 0.5 would show it empty.

The matching is the AP's (:mod:`mtc.evaluation.detection`): per class, detections ranked by
descending score, each a true positive iff its best same-scene same-class GT has IoU > ``t`` and is
not taken by a higher-ranked detection. The true positives of every class are then pooled and ranked
by score: the top ``k`` detections have precision ``TP_k / k`` and recall ``TP_k / (all GT boxes)``;
the operating point is the ``k`` of the best ``F1 = 2 P R / (P + R)`` (the smallest ``k`` on ties),
taken only where the next detection scores lower, so that "score >= threshold" keeps exactly ``k``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ..data.classes import CLASS_NAMES
from .detection import _best_gt, _check_arguments, _flatten, _single_threaded_torch, _true_positives

__all__ = ["OPERATING_POINT_IOU", "OperatingPoint", "best_f1_operating_point"]

OPERATING_POINT_IOU = 0.25  # SUN RGB-D's headline AP threshold


@dataclass(frozen=True)
class OperatingPoint:
    """Detections scoring >= ``score`` (``detections`` of them, over the evaluated scenes) have this
    precision, recall and F1 at IoU > ``iou_threshold``."""

    score: float
    precision: float
    recall: float
    f1: float
    detections: int
    iou_threshold: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def best_f1_operating_point(preds: Sequence[Mapping[str, Any]], gts: Sequence[Mapping[str, Any]],
                            class_names: Sequence[str] = CLASS_NAMES,
                            iou_threshold: float = OPERATING_POINT_IOU) -> OperatingPoint | None:
    """The best-F1 score threshold of ``preds`` against ``gts`` (the arguments of
    :func:`~mtc.evaluation.detection.evaluate_detections`, one IoU threshold); None when there is no
    ground truth or no true positive at all (no threshold is better than another)."""
    names, thresholds = _check_arguments(preds, gts, class_names, [iou_threshold])
    num_classes = len(names)
    pred = _flatten(preds, "preds", num_classes)
    gt = _flatten(gts, "gts", num_classes)
    num_gt = gt.boxes.shape[0]
    if num_gt == 0 or pred.boxes.shape[0] == 0:
        return None
    with _single_threaded_torch():
        best_index, best_iou = _best_gt(pred, gt, num_classes, float(thresholds[0]))
    # Per class ranked as the AP ranks them: the matching (who takes a GT first) depends on it.
    ranked = np.lexsort((-pred.scores, pred.labels))
    class_start = np.searchsorted(pred.labels[ranked], np.arange(num_classes + 1))
    true_positive = np.zeros(pred.boxes.shape[0], dtype=bool)
    for c in range(num_classes):
        members = ranked[class_start[c]:class_start[c + 1]]
        if members.size:
            true_positive[members] = _true_positives(best_index[members], best_iou[members], thresholds)[0]
    order = np.argsort(-pred.scores, kind="stable")
    scores = pred.scores[order]
    tp_cum = np.cumsum(true_positive[order], dtype=np.float64)
    kept = np.arange(1, scores.size + 1, dtype=np.float64)
    precision, recall = tp_cum / kept, tp_cum / num_gt
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(tp_cum > 0, 2 * precision * recall / (precision + recall), 0.0)
    # A threshold can only cut between different scores: the end of each run of equal scores.
    cut = np.r_[scores[1:] < scores[:-1], True]
    f1 = np.where(cut, f1, -1.0)
    best = int(np.argmax(f1))
    if f1[best] <= 0:
        return None
    return OperatingPoint(score=float(scores[best]), precision=float(precision[best]), recall=float(recall[best]),
                          f1=float(f1[best]), detections=best + 1, iou_threshold=float(thresholds[0]))

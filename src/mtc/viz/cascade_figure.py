"""The paper's Fig. 4: one row per scene, every stage's prediction in cascade order, then the ground truth.

For the full MTC-RCNN the row reads::

    1st 2D pred. | 1st 3D pred. | 2nd 2D pred. | 2nd 3D pred. | GT 2D | GT 3D | legend

and for any other cascade the prediction panels follow its stages (``3d3d``: 1st 3D | 2nd 3D | GT ...).

* A **2D panel** is a stage's predicted label map (the argmax of its class probabilities) coloured with
  :func:`mtc.viz.draw.colorize_segmentation`: background black, class ``k`` its tab10 colour.
* A **3D panel** is the scene's RGB with a stage's detections (boxes ``[x, y, z, dx, dy, dz, yaw]`` in
  upright depth coordinates) projected as wireframes through the batch's ``calib_Rtilt`` / ``calib_K``
  (:func:`mtc.viz.draw.draw_boxes_3d`, heading face crossed, score written at the top corner), in the
  colour of the predicted class. Only boxes scoring at least the panel's threshold are drawn:
  ``score_threshold`` is one number for every 3D stage or ``{stage: threshold}`` (what
  :mod:`mtc.engine.figures` passes by default: each stage's best-F1 score). A threshold of 0.5 or more
  draws every Proposer box once: its score is objectness x P(class) with VoteNet's per-class
  proposals, so at most one class of a box can score above 0.5.
* **GT 2D** is the generated segmentation ground truth (ignore pixels white, as the paper's
  supplement shows them); **GT 3D** the GT boxes on the RGB.

Everything is cropped to the scene's unpadded image (``image_size``): the boxes are projected in the
padded image's pixel frame, whose origin the crop keeps. This module only draws; the predictions
come from :mod:`mtc.engine.figures`, which runs the model.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..data import batch as keys
from ..data.classes import SEG_IGNORE
from .draw import colorize_segmentation, draw_boxes_3d, draw_legend, hstack_panels
from .segmentation import HEAD_TITLES, check_label_map, denormalize_rgb, labels_present

__all__ = ["DEFAULT_SCORE_THRESHOLD", "SegmentationPrediction", "DetectionPrediction", "ordinal",
           "prediction_titles", "confident_detections", "threshold_of", "scene_panels", "scene_figure"]

DEFAULT_SCORE_THRESHOLD = 0.5
LEGEND_WIDTH = 150


@dataclass(frozen=True)
class SegmentationPrediction:
    """A 2D stage's prediction for one scene: (H, W) labels in [0, 11) (the padded or the cropped image)."""

    stage: str
    labels: np.ndarray
    head: str | None = None  # which head the labels come from (``dl3``, ``aux``, ``dl3+aux``), for the title


@dataclass(frozen=True)
class DetectionPrediction:
    """A 3D stage's detections for one scene: boxes (D, 7), class labels (D,) in [0, 10), scores (D,)."""

    stage: str
    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray

    @classmethod
    def from_detections(cls, stage: str, detections: Mapping) -> DetectionPrediction:
        """From one scene's entry of :meth:`mtc.models.detector.DetectionStage.detections`."""
        def array(value):
            return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)

        return cls(stage, array(detections["boxes"]).reshape(-1, 7), array(detections["labels"]).reshape(-1),
                   array(detections["scores"]).reshape(-1))


Prediction = SegmentationPrediction | DetectionPrediction
ScoreThreshold = float | Mapping[str, float]  # one for every 3D stage, or per stage name


def ordinal(n: int) -> str:
    """1 -> '1st', 2 -> '2nd', 3 -> '3rd', 4 -> '4th', 11 -> '11th', 21 -> '21st'."""
    if 10 <= n % 100 <= 20:
        return f"{n}th"
    suffix = {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def threshold_of(prediction: DetectionPrediction, score_threshold: ScoreThreshold) -> float:
    """The threshold of ``prediction``'s stage: ``score_threshold`` itself, or its entry for the stage."""
    if not isinstance(score_threshold, Mapping):
        return float(score_threshold)
    if prediction.stage not in score_threshold:
        raise ValueError(f"no score threshold for the 3D stage {prediction.stage!r}; thresholds are given for "
                         f"{sorted(score_threshold)}")
    return float(score_threshold[prediction.stage])


def confident_detections(prediction: DetectionPrediction, score_threshold: float):
    """(boxes, labels, scores) of the detections scoring at least ``score_threshold``."""
    keep = prediction.scores >= score_threshold
    return prediction.boxes[keep], prediction.labels[keep], prediction.scores[keep]


def threshold_text(threshold: float) -> str:
    """Two significant digits where they do not round up past the threshold (0.996 is not "1",
    which would claim that the boxes drawn all score at least 1), else as many as it takes."""
    for digits in range(2, 7):
        text = f"{threshold:.{digits}g}"
        if float(text) <= threshold:
            return text
    return repr(float(threshold))


def prediction_titles(predictions: Sequence[Prediction], score_threshold: ScoreThreshold) -> list[str]:
    """The paper's panel names, counted per modality, with the stage (and head, or box count) in brackets:
    ``1st 2D pred. (painter, DL3+Aux)``, ``1st 3D pred. (proposer, 3 boxes >= 0.5)``."""
    counts = {"2D": 0, "3D": 0}
    titles = []
    for prediction in predictions:
        if isinstance(prediction, SegmentationPrediction):
            counts["2D"] += 1
            head = f", {HEAD_TITLES.get(prediction.head, prediction.head)}" if prediction.head else ""
            titles.append(f"{ordinal(counts['2D'])} 2D pred. ({prediction.stage}{head})")
        elif isinstance(prediction, DetectionPrediction):
            counts["3D"] += 1
            threshold = threshold_of(prediction, score_threshold)
            shown = int((prediction.scores >= threshold).sum())
            titles.append(f"{ordinal(counts['3D'])} 3D pred. ({prediction.stage}, {shown} boxes >= {threshold_text(threshold)})")
        else:
            raise TypeError(f"a prediction must be a SegmentationPrediction or DetectionPrediction, got "
                            f"{type(prediction).__name__}")
    return titles


def _numpy(value) -> np.ndarray:
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


def scene_panels(batch: Mapping, index: int, predictions: Sequence[Prediction],
                 score_threshold: ScoreThreshold = DEFAULT_SCORE_THRESHOLD) -> list[tuple[str, np.ndarray]]:
    """``(title, panel)`` of scene ``index`` of a data batch: one per prediction in order, then GT 2D,
    GT 3D and the legend of the labels shown; all cropped to the scene's ``image_size``."""
    for key in (keys.IMAGE, keys.IMAGE_SIZE, keys.SEG_GT, keys.GT_BOXES, keys.GT_LABELS, keys.GT_VALID,
                keys.CALIB_RTILT, keys.CALIB_K):
        if key not in batch:
            raise ValueError(f"batch lacks the key {key!r}; keys present: {sorted(batch)}")
    height, width = (int(v) for v in _numpy(batch[keys.IMAGE_SIZE][index]).tolist())
    rgb = denormalize_rgb(batch[keys.IMAGE][index][:, :height, :width])
    Rtilt, K = _numpy(batch[keys.CALIB_RTILT][index]), _numpy(batch[keys.CALIB_K][index])
    gt_seg = check_label_map("seg_gt", _numpy(batch[keys.SEG_GT][index]), None, allow_ignore=True)[:height, :width]
    valid = _numpy(batch[keys.GT_VALID][index]).astype(bool)
    gt_boxes, gt_labels = _numpy(batch[keys.GT_BOXES][index])[valid], _numpy(batch[keys.GT_LABELS][index])[valid]

    present = labels_present(gt_seg[gt_seg != SEG_IGNORE]) | {int(label) + 1 for label in gt_labels}
    panels = []
    for title, prediction in zip(prediction_titles(predictions, score_threshold), predictions):
        if isinstance(prediction, SegmentationPrediction):
            labels = check_label_map(f"{prediction.stage} prediction", prediction.labels, None, allow_ignore=False)
            if labels.shape[0] < height or labels.shape[1] < width:
                raise ValueError(f"{prediction.stage} prediction is {labels.shape}, smaller than the scene's image "
                                 f"{(height, width)}")
            labels = labels[:height, :width]
            present |= labels_present(labels)
            panels.append((title, colorize_segmentation(labels)))
        else:
            boxes, labels, scores = confident_detections(prediction, threshold_of(prediction, score_threshold))
            present |= {int(label) + 1 for label in labels}
            panels.append((title, draw_boxes_3d(rgb, boxes, labels, Rtilt, K, scores=scores)))
    panels.append(("GT 2D (white: ignore)", colorize_segmentation(gt_seg)))
    panels.append((f"GT 3D ({len(gt_boxes)} boxes)", draw_boxes_3d(rgb, gt_boxes, gt_labels, Rtilt, K)))
    panels.append(("legend", draw_legend(height, sorted(present | {0}), width=LEGEND_WIDTH)))
    return panels


def scene_figure(batch: Mapping, index: int, predictions: Sequence[Prediction],
                 score_threshold: ScoreThreshold = DEFAULT_SCORE_THRESHOLD) -> np.ndarray:
    """The figure of scene ``index``: :func:`scene_panels` side by side under their titles (RGB uint8)."""
    panels = scene_panels(batch, index, predictions, score_threshold)
    return hstack_panels([panel for _, panel in panels], [title for title, _ in panels])

"""torchmetrics wrappers of the evaluation, for Lightning (single device or DDP).

``DetectionAP`` accumulates scenes (predictions and ground truth) and evaluates them all at
``compute()`` with :func:`~mtc.evaluation.detection.evaluate_detections` -- AP is not a sum of
per-batch parts, so every scene of every rank has to be gathered first. Its states are lists of
flat float64 tensors with ``dist_reduce_fx="cat"`` (boxes flattened, plus the number of boxes of
each scene so that the scenes can be cut apart again): torchmetrics gathers them across DDP ranks
(uneven sizes allowed) and concatenates them rank by rank. Given the scenes' ids, detections of
exactly equal score rank by scene id (``evaluate_detections(scene_order=...)``), so the result
equals a single-process evaluation of the same scenes whatever the rank order; without them such
ties keep the gathered order.

``SegmentationIoU`` keeps a (C, C) confusion matrix, summed over ranks.

In a LightningModule::

    self.val_ap = DetectionAP()
    ...
    def validation_step(self, batch, _):
        self.val_ap.update(predictions, ground_truth, batch["scene_id"])   # lists of per-scene dicts, the ids
    def on_validation_epoch_end(self):
        self.log_dict({f"val/{k}": v for k, v in self.val_ap.compute().items()})
        self.val_ap.reset()
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torchmetrics import Metric
from torchmetrics.utilities.data import dim_zero_cat

from ..data.classes import CLASS_NAMES, NUM_SEG_CLASSES, SEG_BACKGROUND, SEG_CLASS_NAMES, SEG_IGNORE
from ..geometry.boxes import BOX_DIM
from .detection import (MAP_IOU_THRESHOLDS, DetectionResult, EvaluationInputError, _check_arguments,
                        _flatten, evaluate_detections, scene_keys)
from .segmentation import SegmentationResult, confusion_matrix, label_map, segmentation_iou

__all__ = ["DetectionAP", "SegmentationIoU"]

_DETECTION_STATES = ("pred_boxes", "pred_scores", "pred_labels", "pred_counts",
                     "gt_boxes", "gt_labels", "gt_counts", "scene_ids")


class DetectionAP(Metric):
    """SUN RGB-D detection AP/mAP over all scenes seen since the last ``reset()``.

    ``update(preds, gts, scene_ids)`` takes a batch of scenes in the format of
    :func:`~mtc.evaluation.detection.evaluate_detections` (lists of dicts; tensors on any device
    or arrays) and their ids, by which tied scores rank (optional, but then for every batch).
    ``compute()`` returns :meth:`DetectionResult.to_flat_dict` as 0-d float64 tensors (``"mAP"``,
    ``"AP@0.25"``, ``"AP@0.25/bed"``, ...) and keeps the full result in ``self.last_result``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, class_names: Sequence[str] = CLASS_NAMES,
                 iou_thresholds: Sequence[float] = MAP_IOU_THRESHOLDS, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        names, thresholds = _check_arguments([], [], class_names, iou_thresholds)
        self.class_names = names
        self.iou_thresholds = tuple(float(t) for t in thresholds)
        for name in _DETECTION_STATES:
            self.add_state(name, default=[], dist_reduce_fx="cat")
        # The empty tensor torchmetrics gathers for a rank without data takes the metric's dtype:
        # make it match the float64 states.
        self.set_dtype(torch.float64)
        self.last_result: DetectionResult | None = None
        self._scenes_seen = 0

    def update(self, preds: Sequence[Mapping[str, Any]], gts: Sequence[Mapping[str, Any]],
               scene_ids: Sequence[str | int] | None = None) -> None:
        """Add a batch of scenes (``preds[i]`` and ``gts[i]`` describe the same scene, numbered
        ``scene_ids[i]``: give them with every batch or with none)."""
        try:
            _check_arguments(preds, gts, self.class_names, self.iou_thresholds)
            pred = _flatten(preds, "preds", len(self.class_names))
            gt = _flatten(gts, "gts", len(self.class_names))
            numbers = None if scene_ids is None else _scene_numbers(scene_ids, len(preds))
        except EvaluationInputError as error:
            first = self._scenes_seen
            raise EvaluationInputError(f"DetectionAP.update (batch of scenes {first}..{first + len(preds) - 1} "
                                       f"since reset): {error}") from None
        self._scenes_seen += len(preds)

        def store(name: str, values: np.ndarray) -> None:
            getattr(self, name).append(torch.as_tensor(values, dtype=torch.float64, device=self.device).reshape(-1))

        store("pred_boxes", pred.boxes)
        store("pred_scores", pred.scores)
        store("pred_labels", pred.labels)
        store("pred_counts", np.bincount(pred.scenes, minlength=len(preds)))
        store("gt_boxes", gt.boxes)
        store("gt_labels", gt.labels)
        store("gt_counts", np.bincount(gt.scenes, minlength=len(gts)))
        if numbers is not None:
            store("scene_ids", numbers)

    def _flat_state(self, name: str) -> np.ndarray:
        """One accumulated (gathered) state as a flat array."""
        state = getattr(self, name)
        if isinstance(state, list) and not state:
            return np.zeros(0)
        return dim_zero_cat(state).detach().cpu().numpy()

    def _scenes(self) -> tuple[list[dict], list[dict]]:
        """The accumulated (gathered) states cut back into per-scene dicts."""
        flat = self._flat_state
        scenes = []
        for prefix, keys in (("pred", ("boxes", "scores", "labels")), ("gt", ("boxes", "labels"))):
            counts = flat(f"{prefix}_counts").astype(np.int64)
            cuts = np.cumsum(counts)[:-1]
            parts = {key: np.split(flat(f"{prefix}_{key}"), cuts * (BOX_DIM if key == "boxes" else 1))
                     for key in keys}
            scenes.append([{key: (parts[key][i].reshape(-1, BOX_DIM) if key == "boxes"
                                  else parts[key][i].astype(np.int64) if key == "labels" else parts[key][i])
                            for key in keys} for i in range(counts.size)])
        return scenes[0], scenes[1]

    def _scene_order(self, count: int) -> np.ndarray | None:
        """The gathered scenes' ids (None when no update gave them)."""
        numbers = self._flat_state("scene_ids")
        if numbers.size == 0:
            return None
        if numbers.size != count:
            raise EvaluationInputError(f"DetectionAP: scene ids were given for {numbers.size} of {count} scenes; "
                                       "give them with every update or with none")
        return numbers

    def compute(self) -> dict[str, torch.Tensor]:
        preds, gts = self._scenes()
        self.last_result = evaluate_detections(preds, gts, self.class_names, self.iou_thresholds,
                                               scene_order=self._scene_order(len(preds)))
        return {key: torch.tensor(value, dtype=torch.float64)
                for key, value in self.last_result.to_flat_dict().items()}

    def reset(self) -> None:
        super().reset()
        self._scenes_seen = 0


def _scene_numbers(scene_ids: Sequence[str | int], count: int) -> np.ndarray:
    """Scene ids as numbers (:func:`~mtc.evaluation.detection.scene_keys`), the form a metric
    state gathers across ranks."""
    if len(scene_ids) != count:
        raise EvaluationInputError(f"scene_ids must name each of the {count} scenes; got {len(scene_ids)}")
    keys = scene_keys(scene_ids)
    if keys.dtype != np.float64:
        raise EvaluationInputError(f"scene_ids must be numbers (SUN RGB-D's six-digit ids); got "
                                   f"{list(scene_ids)[:5]!r}")
    return keys


class SegmentationIoU(Metric):
    """Dataset-level per-label IoU and mIoU of 2D segmentation (see :mod:`.segmentation`).

    ``update(preds, target)``: ``target`` integer label maps (B, H, W) with ``ignore_index``
    for unlabelled pixels; ``preds`` label maps of the same shape, or scores/logits (B, C, H, W)
    (argmax over C is taken). ``compute()`` returns ``{"mIoU", "mIoU_objects",
    "pixel_accuracy", "IoU/<label>"}`` as 0-d float64 tensors; ``mIoU`` (over all labels incl.
    background) is the paper-comparable figure. The full result is kept in ``self.last_result``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, num_classes: int = NUM_SEG_CLASSES, ignore_index: int = SEG_IGNORE,
                 class_names: Sequence[str] | None = None, background: int | None = SEG_BACKGROUND,
                 **kwargs: Any) -> None:
        super().__init__(**kwargs)
        if class_names is None:
            class_names = SEG_CLASS_NAMES if num_classes == NUM_SEG_CLASSES else tuple(map(str, range(num_classes)))
        if len(class_names) != num_classes:
            raise ValueError(f"SegmentationIoU: {len(class_names)} class names for {num_classes} classes")
        self.num_classes, self.ignore_index = int(num_classes), int(ignore_index)
        self.class_names, self.background = tuple(class_names), background
        self.add_state("confusion", default=torch.zeros(num_classes, num_classes, dtype=torch.long),
                       dist_reduce_fx="sum")
        self.last_result: SegmentationResult | None = None

    def update(self, preds: torch.Tensor | np.ndarray, target: torch.Tensor | np.ndarray) -> None:
        preds = preds if isinstance(preds, torch.Tensor) else torch.as_tensor(np.asarray(preds))
        target = target if isinstance(target, torch.Tensor) else torch.as_tensor(np.asarray(target))
        if preds.ndim == target.ndim + 1 and preds.shape[1] == self.num_classes:
            preds = label_map(preds)
        try:
            confusion = confusion_matrix(preds, target, self.num_classes, self.ignore_index)
            self.confusion += confusion.to(self.confusion.device)
        except ValueError as error:
            raise ValueError(f"SegmentationIoU.update: {error}") from None

    def compute(self) -> dict[str, torch.Tensor]:
        self.last_result = segmentation_iou(self.confusion, self.class_names, self.background)
        return {key: torch.tensor(value, dtype=torch.float64)
                for key, value in self.last_result.to_flat_dict().items()}

"""SUN RGB-D 3D detection AP, exactly as VoteNet's ``eval_det`` and MMDetection3D's ``indoor_eval``.

Definition (per class, per IoU threshold ``t``; VOC "area" AP, ``use_07_metric=False``):

1. All detections of the class over all scenes are ranked by descending score.
2. Each detection looks at the ground-truth boxes **of the same class in its own scene** and
   takes the one of highest rotated 3D IoU (the first one in the scene's order on ties;
   ``ovmax = -inf; if iou > ovmax``). Scenes without such a GT box give it IoU -inf.
3. It is a true positive iff that IoU is **strictly greater** than ``t`` (``ovmax > ovthresh`` in
   VoteNet, ``iou_max > thresh`` in MMDetection3D) **and** that GT box has not been taken by a
   higher-ranked detection; otherwise a false positive. A detection whose best GT is taken does
   *not* fall back to its second-best GT.
4. ``recall = cumsum(tp) / num_gt``, ``precision = cumsum(tp) / max(cumsum(tp + fp), eps)``,
   AP = area under the precision envelope: ``voc_ap(rec, prec, use_07_metric=False)``
   (sentinels ``[0, rec, 1]`` / ``[0, prec, 0]``, running max from the right, sum of
   ``Δrecall x precision`` where recall changes).

The reported recall of a class is its final recall (``rec[-1]``, MMDetection3D's ``AR``). With
``return_curves=True`` the ``rec``/``prec`` arrays themselves are kept (:class:`PRCurve`, one per
class and threshold): the same arrays the AP is computed from, for precision-recall plots.
IoUs are computed once (rotated, exact, float64: :func:`mtc.geometry.box3d_iou_aligned`) for the
same-scene same-class pairs only -- the only pairs the definition looks at -- and reused for
every threshold (pairs whose cheap upper bound is below the smallest threshold are skipped: that
cannot change any result, see ``_best_gt``); matching is vectorised with numpy.

Conventions where the references are silent or differ:

* A class without ground truth in the whole set has AP and recall ``NaN`` and is left out of
  every mean (the references would put a NaN, or crash, into their mean). A class with ground
  truth but no detection has AP 0 and recall 0 (as MMDetection3D and VoteNet's multiprocessing
  evaluator do).
* Detections with equal scores rank by scene, then by their order within the scene: by the
  scenes' ``scene_order`` keys (their ids) when given, so that the figures do not depend on the
  order the scenes arrive in (a DDP validation gathers them rank by rank), else in input order.
  The references use numpy's default (unstable) sort, whose tie order is unspecified. Ties are
  not rare: a float32 sigmoid is exactly 1.0 above ~17, so confident detections tie at 1.
* The IoU is exact also for degenerate pairs. VoteNet's ``polygon_clip`` can be wrong when edges
  are collinear (e.g. a box shifted along its own heading), see :mod:`mtc.geometry.iou`; there
  the two evaluations can differ, and this one is right.
* The paper's mAP (Sec. 4.1) is the mean of the per-threshold means over the 15 thresholds
  0.25, 0.30, ..., 0.95 (``MAP_IOU_THRESHOLDS``, the default); with other thresholds it is the
  mean over the given ones.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ..data.classes import CLASS_NAMES
from ..geometry.boxes import BOX_DIM
from ..geometry.iou import box3d_iou_aligned, box3d_iou_upper_bound

__all__ = ["MAP_IOU_THRESHOLDS", "PAPER_IOU_THRESHOLDS", "DetectionResult", "EvaluationInputError", "PRCurve",
           "evaluate_detections", "scene_keys", "voc_ap", "threshold_key", "check_iou_thresholds"]

# 0.25, 0.30, ..., 0.95 (rounded so that 0.7 is the double nearest 0.7, not 0.25 + 9 * 0.05).
MAP_IOU_THRESHOLDS: tuple[float, ...] = tuple(round(0.25 + 0.05 * i, 2) for i in range(15))
PAPER_IOU_THRESHOLDS: tuple[float, ...] = (0.25, 0.5, 0.75)


class EvaluationInputError(ValueError):
    """Evaluation inputs that are malformed; the message names the scene index and the field."""


def threshold_key(threshold: float) -> str:
    """The name a threshold has in result keys: ``0.25 -> "0.25"``, ``0.5 -> "0.50"``; one with
    more digits keeps them, ``0.125 -> "0.125"`` (not the "0.12" of another threshold)."""
    short = f"{threshold:.2f}"
    return short if float(short) == float(threshold) else repr(float(threshold))


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall of one class at one IoU threshold, along its detections ranked by
    descending score (element ``i``: the top ``i + 1`` detections). All (n,) float64; n = 0 for a
    class with ground truth but no detection. ``voc_ap(recall, precision)`` is the class's AP."""

    scores: np.ndarray
    recall: np.ndarray
    precision: np.ndarray


@dataclass(frozen=True)
class DetectionResult:
    """AP and recall of every class at every IoU threshold.

    Arrays are float64; rows follow ``iou_thresholds``, columns ``class_names``. Classes without
    ground truth hold NaN and are excluded from the means.

    Attributes:
        class_names: the classes, in label order.
        iou_thresholds: the thresholds, in the given order.
        ap: (T, C) average precision.
        recall: (T, C) final recall.
        num_gt: (C,) ground-truth boxes per class.
        num_predictions: (C,) detections per class.
        mean_ap: (T,) mean AP over the classes with ground truth ("AP@0.25" etc. in the paper).
        mean_recall: (T,) mean recall over the same classes.
        map: mean of ``mean_ap`` over the thresholds: the paper's mAP (AP_.25:.95) with the
            default thresholds.
        curves: with ``evaluate_detections(..., return_curves=True)``, ``{(threshold_key(t),
            class_name): PRCurve}`` for every threshold and every class with ground truth; else None.
    """

    class_names: tuple[str, ...]
    iou_thresholds: tuple[float, ...]
    ap: np.ndarray
    recall: np.ndarray
    num_gt: np.ndarray
    num_predictions: np.ndarray
    mean_ap: np.ndarray
    mean_recall: np.ndarray
    map: float
    curves: Mapping[tuple[str, str], PRCurve] | None = field(default=None, compare=False, repr=False)

    def _threshold_index(self, threshold: float) -> int:
        for index, value in enumerate(self.iou_thresholds):
            if math.isclose(value, threshold, abs_tol=1e-9):
                return index
        raise KeyError(f"IoU threshold {threshold} was not evaluated; have {self.iou_thresholds}")

    def ap_at(self, threshold: float, class_name: str | None = None) -> float:
        """AP of ``class_name`` (or the class mean, for ``None``) at ``threshold``."""
        row = self._threshold_index(threshold)
        if class_name is None:
            return float(self.mean_ap[row])
        return float(self.ap[row, self.class_names.index(class_name)])

    @property
    def class_map(self) -> np.ndarray:
        """(C,) per-class AP averaged over the thresholds (the paper's per-category mAP)."""
        return self.ap.mean(0) if len(self.iou_thresholds) else np.full(len(self.class_names), np.nan)

    def to_flat_dict(self) -> dict[str, float]:
        """Every figure under a stable name, for loggers, :func:`evaluate_repeated` and tables::

            "mAP"                    mean over thresholds (the paper's mAP)
            "AP@0.25", "AR@0.25"     class means at one threshold
            "AP@0.25/bed", "AR@0.25/bed", "mAP/bed"   per class
        """
        flat = {"mAP": float(self.map)}
        for row, threshold in enumerate(self.iou_thresholds):
            key = threshold_key(threshold)
            flat[f"AP@{key}"] = float(self.mean_ap[row])
            flat[f"AR@{key}"] = float(self.mean_recall[row])
        for column, name in enumerate(self.class_names):
            flat[f"mAP/{name}"] = float(self.class_map[column])
            for row, threshold in enumerate(self.iou_thresholds):
                key = threshold_key(threshold)
                flat[f"AP@{key}/{name}"] = float(self.ap[row, column])
                flat[f"AR@{key}/{name}"] = float(self.recall[row, column])
        return flat


def voc_ap(recall: np.ndarray, precision: np.ndarray) -> np.ndarray | float:
    """VOC "area" AP (``voc_ap(rec, prec, use_07_metric=False)``), vectorised over leading axes.

    ``recall``, ``precision`` (..., n) along the ranked detections (last axis). Returns a float
    for 1-D input, else an array of the leading shape.
    """
    recall, precision = np.asarray(recall, np.float64), np.asarray(precision, np.float64)
    lead = recall.shape[:-1]
    mrec = np.concatenate([np.zeros(lead + (1,)), recall, np.ones(lead + (1,))], -1)
    mpre = np.concatenate([np.zeros(lead + (1,)), precision, np.zeros(lead + (1,))], -1)
    envelope = np.maximum.accumulate(mpre[..., ::-1], axis=-1)[..., ::-1]
    # Where recall does not change the increment is exactly 0, the same as skipping it.
    ap = ((mrec[..., 1:] - mrec[..., :-1]) * envelope[..., 1:]).sum(-1)
    return float(ap) if not lead else ap


# ----------------------------------------------------------------------------------------------
# Input checking and flattening


def _to_numpy(value: Any, where: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except Exception as error:  # ragged lists and the like
        raise EvaluationInputError(f"{where} is not an array: {error}") from None
    if array.dtype == object:
        raise EvaluationInputError(f"{where} is not a numeric array")
    return array


def _field(scene: Any, index: int, kind: str, key: str) -> np.ndarray:
    if not isinstance(scene, dict) and not isinstance(scene, Mapping):
        raise EvaluationInputError(f"{kind}[{index}] must be a dict with keys boxes/labels"
                                   f"{'/scores' if kind == 'preds' else ''}; got {type(scene).__name__}")
    if key not in scene:
        raise EvaluationInputError(f"{kind}[{index}] is missing the field {key!r}")
    value = scene[key]
    if isinstance(value, np.ndarray):
        array = value
    else:
        array = _to_numpy(value, f"{kind}[{index}][{key!r}]")
    if array.dtype.kind not in "biuf":
        raise EvaluationInputError(f"{kind}[{index}][{key!r}] must be numeric, got dtype {array.dtype}")
    return array


@dataclass
class _Flat:
    """All scenes' boxes concatenated, with the scene index of each."""

    boxes: np.ndarray   # (P, 7) float64
    labels: np.ndarray  # (P,) int64
    scenes: np.ndarray  # (P,) int64
    scores: np.ndarray | None = None  # (P,) float64


def _flatten(scenes: Sequence[Any], kind: str, num_classes: int) -> _Flat:
    with_scores = kind == "preds"
    keys = ("boxes", "scores", "labels") if with_scores else ("boxes", "labels")
    columns: dict[str, list[np.ndarray]] = {key: [] for key in keys}
    counts = np.zeros(len(scenes), dtype=np.int64)
    for index, scene in enumerate(scenes):
        boxes = _field(scene, index, kind, "boxes")
        if boxes.size == 0:
            boxes = boxes.reshape(0, BOX_DIM)
        if boxes.ndim != 2 or boxes.shape[1] != BOX_DIM:
            raise EvaluationInputError(f"{kind}[{index}]['boxes'] must have shape (K, {BOX_DIM}) "
                                       f"([x, y, z, dx, dy, dz, yaw]); got {boxes.shape}")
        count = boxes.shape[0]
        columns["boxes"].append(boxes)
        for key in keys[1:]:
            value = _field(scene, index, kind, key)
            if value.shape != (count,) and not (count == 0 and value.size == 0):
                raise EvaluationInputError(f"{kind}[{index}][{key!r}] must have shape ({count},) to "
                                           f"match its boxes; got {value.shape}")
            columns[key].append(value.reshape(count))
        counts[index] = count
    scene_ids = np.repeat(np.arange(len(scenes), dtype=np.int64), counts)

    def concat(key: str, dtype) -> np.ndarray:
        parts = columns[key]
        shape = (0, BOX_DIM) if key == "boxes" else (0,)
        return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(shape, dtype)

    def fail(bad: np.ndarray, message: str) -> None:
        if bad.any():
            scene = int(scene_ids[np.flatnonzero(bad)[0]])
            raise EvaluationInputError(f"{kind}[{scene}][{message}")

    boxes = concat("boxes", np.float64)
    fail(~np.isfinite(boxes).all(1), "'boxes'] contains NaN or infinite values")
    fail((boxes[:, 3:6] < 0).any(1), "'boxes'] has negative sizes (dx, dy, dz must be >= 0)")
    raw_labels = concat("labels", np.float64)
    fail(~np.isfinite(raw_labels) | (raw_labels != np.round(raw_labels)),
         "'labels'] must be integers")
    fail((raw_labels < 0) | (raw_labels >= num_classes),
         f"'labels'] out of range: class indices must be in [0, {num_classes})")
    flat = _Flat(boxes=boxes, labels=raw_labels.astype(np.int64), scenes=scene_ids)
    if with_scores:
        flat.scores = concat("scores", np.float64)
        fail(~np.isfinite(flat.scores), "'scores'] contains NaN or infinite values")
    return flat


def _check_arguments(preds, gts, class_names, iou_thresholds) -> tuple[tuple[str, ...], np.ndarray]:
    for name, value in (("preds", preds), ("gts", gts)):
        if isinstance(value, (Mapping, str, bytes)) or not isinstance(value, Sequence):
            raise EvaluationInputError(f"{name} must be a list with one dict per scene, "
                                       f"got {type(value).__name__}")
    if len(preds) != len(gts):
        raise EvaluationInputError(f"preds and gts must list the same scenes: got {len(preds)} "
                                   f"prediction scenes and {len(gts)} ground-truth scenes")
    names = tuple(class_names)
    if not names or not all(isinstance(n, str) and n for n in names) or len(set(names)) != len(names):
        raise EvaluationInputError(f"class_names must be distinct non-empty strings, got {class_names!r}")
    return names, check_iou_thresholds(iou_thresholds)


def check_iou_thresholds(iou_thresholds) -> np.ndarray:
    """``iou_thresholds`` as float64, if a non-empty list of distinct values in [0, 1); else
    :class:`EvaluationInputError` (also what a run's ``eval.iou_thresholds`` is checked with before
    it trains, :func:`mtc.engine.evaluate.check_evaluation_settings`)."""
    try:
        thresholds = np.asarray(list(iou_thresholds), dtype=np.float64)
    except (TypeError, ValueError):
        thresholds = np.empty((0, 0))
    if thresholds.ndim != 1 or thresholds.size == 0 or not np.isfinite(thresholds).all() \
            or (thresholds < 0).any() or (thresholds >= 1).any():
        raise EvaluationInputError(f"iou_thresholds must be a non-empty list of values in [0, 1), "
                                   f"got {iou_thresholds!r}")
    if len(set(threshold_key(t) for t in thresholds)) != thresholds.size:
        raise EvaluationInputError(f"iou_thresholds has duplicates: {iou_thresholds!r}")
    return thresholds


# ----------------------------------------------------------------------------------------------
# Matching


def _best_gt(pred: _Flat, gt: _Flat, num_classes: int, min_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Per detection: the highest-IoU same-scene same-class GT (first on ties) and that IoU.

    Returns (GT index (P,) int64, -1 where the scene has no GT of the class; IoU (P,) float64,
    -inf there). Only an IoU above ``min_threshold`` (the smallest evaluated threshold) can make
    a true positive, so pairs whose cheap upper bound (:func:`box3d_iou_upper_bound`) is below it
    skip the exact computation and count as IoU 0: the result is unchanged, because such a pair
    can neither be the best GT of a detection that has one above the threshold, nor turn a
    detection whose best IoU is below every threshold into a true positive.
    """
    num_pred = pred.boxes.shape[0]
    best_index = np.full(num_pred, -1, dtype=np.int64)
    best_iou = np.full(num_pred, -np.inf)
    if num_pred == 0 or gt.boxes.shape[0] == 0:
        return best_index, best_iou
    gt_key = gt.scenes * num_classes + gt.labels
    gt_order = np.argsort(gt_key, kind="stable")   # keeps each scene's GT order within a key
    sorted_key = gt_key[gt_order]
    pred_key = pred.scenes * num_classes + pred.labels
    low = np.searchsorted(sorted_key, pred_key, "left")
    counts = np.searchsorted(sorted_key, pred_key, "right") - low
    total = int(counts.sum())
    if total == 0:
        return best_index, best_iou
    pair_pred = np.repeat(np.arange(num_pred), counts)
    starts = np.cumsum(counts) - counts
    pair_gt = gt_order[low[pair_pred] + np.arange(total) - starts[pair_pred]]
    boxes_a, boxes_b = pred.boxes[pair_pred], gt.boxes[pair_gt]
    iou = np.zeros(total)
    # The 1e-6 slack keeps pairs whose bound and exact IoU tie with the threshold up to rounding.
    needed = np.flatnonzero(box3d_iou_upper_bound(boxes_a, boxes_b) > min_threshold - 1e-6)
    if needed.size:
        iou[needed] = box3d_iou_aligned(boxes_a[needed], boxes_b[needed], dtype=np.float64, validate=False)
    has_gt = counts > 0
    best_iou[has_gt] = np.maximum.reduceat(iou, starts[has_gt])
    # First pair reaching the maximum, per detection (pairs are grouped by detection, in GT order).
    at_max = np.flatnonzero(iou == best_iou[pair_pred])
    detections, first = np.unique(pair_pred[at_max], return_index=True)
    best_index[detections] = pair_gt[at_max[first]]
    return best_index, best_iou


@contextlib.contextmanager
def _single_threaded_torch():
    """Run torch's intra-op work on one thread for the duration (restored afterwards).

    The IoU kernels run many small ops (chunks of 4096 pairs). When the CPU is shared --
    dataloader workers, other jobs -- torch's intra-op threads wait for each other at every op:
    on a 2-core machine under load the SUN RGB-D-size benchmark took 3.6-6.3 s with 2 threads
    and 1.1 s with 1 (1.0 s with 2 threads on an idle machine). ``torch.set_num_threads`` is
    process-wide, so evaluation should not run concurrently with torch work in other Python
    threads of the same process.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _true_positives(best_index: np.ndarray, best_iou: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """(T, n) bool TP flags of ranked detections (one class): a detection is a TP at ``t`` iff its
    IoU > t and no higher-ranked detection took the same GT at ``t``."""
    # Group detections by their GT (stable: ranked order within a group); the first hit in each
    # group is the TP, found with a running count of hits within the group.
    order = np.argsort(best_index, kind="stable")
    group_id = best_index[order]
    hit = (best_iou[order][None, :] > thresholds[:, None]) & (group_id >= 0)[None, :]   # (T, n)
    running = np.cumsum(hit, axis=1, dtype=np.int32)
    group_start = np.flatnonzero(np.r_[True, group_id[1:] != group_id[:-1]])
    sizes = np.diff(np.r_[group_start, order.size])
    before = np.zeros((thresholds.size, group_start.size), dtype=np.int32)
    before[:, 1:] = running[:, group_start[1:] - 1]
    first_hit = hit & (running - np.repeat(before, sizes, axis=1) == 1)
    tp = np.empty_like(first_hit)
    tp[:, order] = first_hit
    return tp


# float64 holds every integer up to 2**53 exactly: the form DetectionAP gathers scene ids in.
_EXACT_INTEGERS = 2 ** 53


def scene_keys(scene_ids: Sequence) -> np.ndarray:
    """Scene ids as sortable keys: float64 numbers when every id is an integer (``"000201"`` and
    ``201`` alike), else text for all of them. EvaluationInputError for a number that is not an
    integer, one beyond float64's exact integers, and for an id given twice."""
    def number(key) -> int | None:
        if isinstance(key, (float, np.floating)) and not float(key).is_integer():
            raise EvaluationInputError(f"scene id {key!r} is not an integer")
        try:
            value = int(key)
        except (TypeError, ValueError):
            return None
        if abs(value) >= _EXACT_INTEGERS:
            raise EvaluationInputError(f"scene id {key!r} is too large to rank exactly (|id| < 2**53)")
        return value

    numbers = [number(key) for key in scene_ids]
    keys = (np.array(numbers, dtype=np.float64) if None not in numbers
            else np.array([str(key) for key in scene_ids]))
    if np.unique(keys).size != keys.size:
        raise EvaluationInputError(f"scene ids must differ; {len(keys) - np.unique(keys).size} of "
                                   f"{len(keys)} repeat another (as numbers: '7' and '007' are one id)")
    return keys


def evaluate_detections(preds: Sequence[Mapping[str, Any]], gts: Sequence[Mapping[str, Any]],
                        class_names: Sequence[str] = CLASS_NAMES,
                        iou_thresholds: Sequence[float] = MAP_IOU_THRESHOLDS,
                        return_curves: bool = False, scene_order: Sequence | None = None) -> DetectionResult:
    """AP and recall of every class at every IoU threshold (the definition is in the module doc).

    Args:
        preds: one dict per scene with ``boxes`` (K, 7) in the project box convention, ``scores``
            (K,) and ``labels`` (K,) (ints indexing ``class_names``). Torch tensors (any device)
            or numpy arrays; K may be 0.
        gts: one dict per scene, same scenes in the same order, with ``boxes`` (M, 7) and
            ``labels`` (M,); M may be 0.
        class_names: the class of each label (default: the 10 SUN RGB-D classes, VoteNet order).
        iou_thresholds: thresholds ``t`` (a TP needs IoU > t); default the paper's 15
            (0.25:0.95:0.05).
        return_curves: also keep every class's precision-recall curve at every threshold
            (``DetectionResult.curves``); the figures are the same either way.
        scene_order: each scene's id: detections of equal score rank by it (numerically when
            every id is an integer, else as text: :func:`scene_keys`), whatever the scenes' order
            in ``preds``; default: the input order.

    Returns:
        A :class:`DetectionResult`.

    Raises:
        EvaluationInputError (a ValueError) naming the scene index and the field, for a wrong
        shape, NaN/inf values, negative sizes, non-integer or out-of-range labels, a missing key,
        or a different number of scenes in ``preds`` and ``gts``.
    """
    names, thresholds = _check_arguments(preds, gts, class_names, iou_thresholds)
    num_classes = len(names)
    pred = _flatten(preds, "preds", num_classes)
    gt = _flatten(gts, "gts", num_classes)
    if scene_order is not None and len(scene_order) != len(preds):
        raise EvaluationInputError(f"scene_order must have one key per scene: got {len(scene_order)} for "
                                   f"{len(preds)} scenes")
    with _single_threaded_torch():
        best_index, best_iou = _best_gt(pred, gt, num_classes, float(thresholds.min()))

    num_gt = np.bincount(gt.labels, minlength=num_classes)
    num_pred = np.bincount(pred.labels, minlength=num_classes)
    ap = np.full((thresholds.size, num_classes), np.nan)
    recall = np.full((thresholds.size, num_classes), np.nan)
    # Rank by class, then descending score, then scene (its scene_order key, else its position);
    # np.lexsort is stable, so the detections of one scene keep their order.
    scene_rank = (pred.scenes if scene_order is None
                  else np.unique(scene_keys(scene_order), return_inverse=True)[1].reshape(-1)[pred.scenes])
    ranked = np.lexsort((scene_rank, -pred.scores, pred.labels))
    class_start = np.searchsorted(pred.labels[ranked], np.arange(num_classes + 1))
    eps = np.finfo(np.float64).eps
    curves: dict[tuple[str, str], PRCurve] | None = {} if return_curves else None
    keys = [threshold_key(t) for t in thresholds]
    for c in range(num_classes):
        if num_gt[c] == 0:
            continue  # no GT: AP undefined (NaN), left out of the means
        members = ranked[class_start[c]:class_start[c + 1]]
        if members.size == 0:
            ap[:, c] = 0.0
            recall[:, c] = 0.0
            if curves is not None:
                curves.update({(key, names[c]): PRCurve(np.zeros(0), np.zeros(0), np.zeros(0)) for key in keys})
            continue
        tp = _true_positives(best_index[members], best_iou[members], thresholds)   # (T, n)
        tp_cum = np.cumsum(tp, axis=1, dtype=np.float64)
        # fp_cum = rank - tp_cum exactly (integers in float64), as cumsum(fp) would give.
        fp_cum = np.arange(1, members.size + 1, dtype=np.float64)[None, :] - tp_cum
        rec = tp_cum / float(num_gt[c])
        prec = tp_cum / np.maximum(tp_cum + fp_cum, eps)
        ap[:, c] = voc_ap(rec, prec)
        recall[:, c] = rec[:, -1]
        if curves is not None:
            scores = pred.scores[members]
            curves.update({(key, names[c]): PRCurve(scores, rec[row], prec[row]) for row, key in enumerate(keys)})

    evaluated = num_gt > 0
    if evaluated.any():
        mean_ap = ap[:, evaluated].mean(1)
        mean_recall = recall[:, evaluated].mean(1)
        overall = float(mean_ap.mean())
    else:
        mean_ap = np.full(thresholds.size, np.nan)
        mean_recall = np.full(thresholds.size, np.nan)
        overall = float("nan")
    return DetectionResult(class_names=names, iou_thresholds=tuple(float(t) for t in thresholds),
                           ap=ap, recall=recall, num_gt=num_gt, num_predictions=num_pred,
                           mean_ap=mean_ap, mean_recall=mean_recall, map=overall, curves=curves)

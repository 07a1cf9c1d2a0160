"""3D non-maximum suppression as VoteNet and MMDetection3D run it on SUN RGB-D.

VoteNet (``nms_3d_faster_samecls`` in ``utils/nms.py``, called by ``parse_predictions`` with
``nms_iou=0.25``, ``use_old_type_nms=False``, ``cls_nms=True``) and MMDetection3D
(``aligned_3d_nms`` in VoteHead) both do the same thing (the empty-box filter before it differs by
one point: :mod:`mtc.models.postprocess`):

* the boxes compared are the **axis-aligned extents of the rotated corners**
  (:func:`~mtc.geometry.boxes_to_axis_aligned`), not the rotated boxes;
* IoU = intersection / (vol_i + vol_j - intersection), volumes ``(x2-x1)(y2-y1)(z2-z1)`` with
  **no "+1"** (metric coordinates);
* greedy: take the highest-scoring remaining box, drop every remaining box of the **same class**
  whose IoU with it is **strictly greater** than the threshold (``o > overlap_threshold``;
  MMDetection3D keeps ``iou <= thresh``), repeat;
* scores tied: both sort ascending (``np.argsort`` / ``torch.argsort``) and pop from the end,
  so under a stable sort the tied box with the *larger index* is taken first. Here ties are
  broken exactly that way (deterministically).

One detail differs between the two references: for two zero-volume boxes, ``0 / 0`` is NaN,
which VoteNet keeps (``NaN > t`` is False) and MMDetection3D drops (``NaN <= t`` is False).
Here a pair with an empty union has IoU 0, i.e. VoteNet's behaviour.

:func:`nms_3d` also offers the exact rotated IoU (``mode="rotated"``) and class-agnostic
suppression (``labels=None``). :func:`per_class_proposals` expands the kept boxes the way
VoteNet's and MMDetection3D's SUN RGB-D evaluation does (``per_class_proposal=True``).
"""

from __future__ import annotations

from typing import Literal, Sequence

import numpy as np
import torch

from .boxes import BOX_DIM, accepts_numpy, boxes_to_axis_aligned
from .iou import axis_aligned_iou, box3d_iou

__all__ = ["nms_3d", "batched_nms_3d", "per_class_proposals", "NMS_IOU_THRESHOLD",
           "PROPOSAL_SCORE_THRESHOLD"]

NMS_IOU_THRESHOLD = 0.25          # VoteNet / MMDetection3D SUN RGB-D test setting
PROPOSAL_SCORE_THRESHOLD = 0.05   # VoteNet eval ``conf_thresh``, MMDetection3D ``score_thr``

NmsMode = Literal["axis_aligned", "rotated"]


def _check_inputs(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None,
                  iou_threshold: float, mode: str) -> None:
    if not isinstance(boxes, torch.Tensor) or boxes.ndim != 2 or boxes.shape[1] != BOX_DIM:
        raise ValueError(f"nms boxes must have shape (K, {BOX_DIM}); got "
                         f"{tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__}")
    k = boxes.shape[0]
    if not isinstance(scores, torch.Tensor) or scores.shape != (k,):
        raise ValueError(f"nms scores must have shape ({k},) to match boxes; got "
                         f"{tuple(scores.shape) if isinstance(scores, torch.Tensor) else type(scores).__name__}")
    if labels is not None and (not isinstance(labels, torch.Tensor) or labels.shape != (k,)):
        raise ValueError(f"nms labels must have shape ({k},) to match boxes, or be None; got "
                         f"{tuple(labels.shape) if isinstance(labels, torch.Tensor) else type(labels).__name__}")
    if mode not in ("axis_aligned", "rotated"):
        raise ValueError(f"nms mode must be 'axis_aligned' or 'rotated', got {mode!r}")
    if not 0 <= float(iou_threshold) <= 1:
        raise ValueError(f"nms iou_threshold must be in [0, 1], got {iou_threshold}")
    if k and not bool(torch.isfinite(scores).all()):
        raise ValueError("nms scores contain NaN or infinite values")
    if k and not bool(torch.isfinite(boxes).all()):
        raise ValueError("nms boxes contain NaN or infinite values")
    if k and bool((boxes[:, 3:6] < 0).any()):
        raise ValueError("nms boxes have negative sizes (dx, dy, dz must be >= 0)")


def _overlap_matrix(boxes: torch.Tensor, mode: str) -> torch.Tensor:
    if mode == "axis_aligned":
        extents = boxes_to_axis_aligned(boxes)
        return axis_aligned_iou(extents, extents)
    return box3d_iou(boxes, boxes)


def _greedy(suppresses: np.ndarray) -> list[int]:
    """Greedy pass over boxes already sorted by descending score.

    ``suppresses[i, j]`` (bool, K x K): box i removes box j if i is kept. Returns the kept
    positions in order. A loop over kept boxes with one vectorised row update each: K <= a few
    thousand in practice, so the K x K matrix (computed once) dominates.
    """
    k = suppresses.shape[0]
    removed = np.zeros(k, dtype=bool)
    kept = []
    for i in range(k):
        if removed[i]:
            continue
        kept.append(i)
        removed |= suppresses[i]
    return kept


def _descending_order(scores: torch.Tensor) -> torch.Tensor:
    # Stable ascending sort, reversed: ties taken larger-index first, as VoteNet's
    # ``I = np.argsort(score); i = I[-1]`` does with a stable sort.
    return torch.argsort(scores, stable=True).flip(0)


@accepts_numpy
def nms_3d(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None = None,
           iou_threshold: float = NMS_IOU_THRESHOLD, mode: NmsMode = "axis_aligned") -> torch.Tensor:
    """Greedy 3D NMS; returns the kept indices (int64), by descending score.

    ``boxes`` (K, 7) in the project convention, ``scores`` (K,), ``labels`` (K,) ints: boxes
    suppress only boxes of the same label; ``None`` suppresses across labels (class-agnostic).
    A box is removed when its IoU with a kept, higher-ranked box is strictly above
    ``iou_threshold``. ``mode="axis_aligned"`` (default) compares the axis-aligned extents of the
    rotated corners, exactly as VoteNet/MMDetection3D's SUN RGB-D NMS (see the module doc);
    ``mode="rotated"`` uses the exact rotated 3D IoU.
    """
    _check_inputs(boxes, scores, labels, iou_threshold, mode)
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = _descending_order(scores)
    ranked = boxes[order]
    suppresses = _overlap_matrix(ranked, mode) > float(iou_threshold)
    if labels is not None:
        ranked_labels = labels[order]
        suppresses &= ranked_labels[:, None] == ranked_labels[None, :]
    # Only lower-ranked boxes can be removed by a kept one.
    suppresses = torch.triu(suppresses, diagonal=1)
    kept = _greedy(suppresses.cpu().numpy())
    return order[torch.as_tensor(kept, dtype=torch.long, device=boxes.device)]


def batched_nms_3d(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor | None = None,
                   valid: torch.Tensor | None = None, iou_threshold: float = NMS_IOU_THRESHOLD,
                   mode: NmsMode = "axis_aligned") -> list[torch.Tensor]:
    """:func:`nms_3d` on each scene of a batch.

    ``boxes`` (B, K, 7), ``scores`` (B, K), ``labels`` (B, K) or None, ``valid`` (B, K) bool or
    None: boxes with ``valid=False`` take no part (VoteNet's ``nonempty_box_mask``, the boxes with
    too few points). Returns B int64 tensors of kept indices into K, by descending score.
    """
    if not isinstance(boxes, torch.Tensor) or boxes.ndim != 3 or boxes.shape[2] != BOX_DIM:
        raise ValueError(f"batched_nms_3d boxes must have shape (B, K, {BOX_DIM}); got "
                         f"{tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__}")
    shape = tuple(boxes.shape[:2])
    for name, value in (("scores", scores), ("labels", labels), ("valid", valid)):
        if value is not None and (not isinstance(value, torch.Tensor) or tuple(value.shape) != shape):
            raise ValueError(f"batched_nms_3d {name} must have shape {shape} to match boxes; got "
                             f"{tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__}")
    kept = []
    for scene in range(shape[0]):
        index = torch.arange(shape[1], device=boxes.device)
        if valid is not None:
            index = index[valid[scene].bool()]
        try:
            keep = nms_3d(boxes[scene, index], scores[scene, index],
                          None if labels is None else labels[scene, index], iou_threshold, mode)
        except ValueError as error:
            raise ValueError(f"batched_nms_3d scene {scene}: {error}") from None
        kept.append(index[keep])
    return kept


@accepts_numpy
def per_class_proposals(boxes: torch.Tensor, objectness: torch.Tensor, class_probs: torch.Tensor,
                        keep: torch.Tensor | Sequence[int] | None = None,
                        score_threshold: float = PROPOSAL_SCORE_THRESHOLD
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Expand kept proposals into one detection per class, as VoteNet's SUN RGB-D evaluation does.

    VoteNet's ``parse_predictions`` with ``per_class_proposal=True`` (and MMDetection3D's
    ``VoteHead`` with ``test_cfg.per_class_proposal``) emits every box that survived NMS and has
    ``objectness > score_threshold`` (strict) once **for every class** ``c``, with score
    ``objectness * class_probs[:, c]``, so that AP of class ``c`` sees the box ranked by its
    probability of being a ``c``.

    ``boxes`` (K, 7), ``objectness`` (K,) in [0, 1], ``class_probs`` (K, C) (softmax
    probabilities), ``keep`` the indices (or a (K,) bool mask) kept by NMS, ``None`` for all.
    Returns ``(boxes (K'C, 7), scores (K'C,), labels (K'C,) int64)``, class-major (all boxes for
    class 0, then class 1, ...) and boxes in ascending index order within a class, which is the
    references' order.
    """
    if not isinstance(boxes, torch.Tensor) or boxes.ndim != 2 or boxes.shape[1] != BOX_DIM:
        raise ValueError(f"per_class_proposals boxes must have shape (K, {BOX_DIM}); got "
                         f"{tuple(boxes.shape) if isinstance(boxes, torch.Tensor) else type(boxes).__name__}")
    k = boxes.shape[0]
    if not isinstance(objectness, torch.Tensor) or objectness.shape != (k,):
        raise ValueError(f"per_class_proposals objectness must have shape ({k},)")
    if not isinstance(class_probs, torch.Tensor) or class_probs.ndim != 2 or class_probs.shape[0] != k:
        raise ValueError(f"per_class_proposals class_probs must have shape ({k}, C)")
    if k and not (bool(torch.isfinite(objectness).all()) and bool(torch.isfinite(class_probs).all())):
        raise ValueError("per_class_proposals objectness/class_probs contain NaN or infinite values")
    selected = torch.zeros(k, dtype=torch.bool, device=boxes.device)
    if keep is None:
        selected[:] = True
    else:
        keep = torch.as_tensor(np.asarray(keep) if not isinstance(keep, torch.Tensor) else keep,
                               device=boxes.device)
        if keep.dtype == torch.bool:
            if keep.shape != (k,):
                raise ValueError(f"per_class_proposals keep mask must have shape ({k},)")
            selected = keep.clone()
        else:
            if keep.numel() and (int(keep.min()) < 0 or int(keep.max()) >= k):
                raise ValueError(f"per_class_proposals keep indices must be in [0, {k})")
            selected[keep.long()] = True
    selected &= objectness > float(score_threshold)
    index = selected.nonzero().squeeze(1)             # ascending, as the references iterate
    num_classes = class_probs.shape[1]
    scores = (objectness[index, None] * class_probs[index]).T.reshape(-1)     # class-major
    labels = torch.arange(num_classes, device=boxes.device).repeat_interleave(index.numel())
    return boxes[index].repeat(num_classes, 1), scores, labels

"""The Refiner's targets (paper §3.6, Eq. 4-6): proposal-to-GT matching, box residuals, IoU targets.

Residual encoding (LiDAR-RCNN's, in the proposal's canonical frame)
-------------------------------------------------------------------
For a proposal ``p = [x, y, z, dx, dy, dz, yaw]`` and a box ``g`` (the box convention of
:mod:`mtc.geometry.boxes`), the 7 residuals, in the box convention's order (the paper's
``l, w, h`` are ``dx, dy, dz``), are::

    [cx / dx_p, cy / dy_p, cz / dz_p,            c = to_box_frame(centre of g, p): g's centre in p's frame
     log(dx_g / dx_p), log(dy_g / dy_p), log(dz_g / dz_p),
     limit_period(yaw_g - yaw_p, period=pi)]     in [-pi/2, pi/2)

and :func:`decode_residuals` is the exact inverse of the first six. **Heading**: ``g`` and
``g`` turned by ``pi`` are the same box (same corners, same IoU -- dx stays along the same axis), so
the heading residual is taken modulo ``pi``: the target is always the nearer of the two
equivalent headings (LiDAR-RCNN's ``get_heading_residual`` picks the smaller of the two residuals
the same way) and never asks the network for a half turn. Decoding gives ``yaw_p + residual``
wrapped into ``[-pi, pi)``, which is ``yaw_g`` or ``yaw_g +- pi``: the same box. Residual sizes are
clamped to ``+-MAX_LOG_SIZE_RESIDUAL`` when decoding (a factor of 100) so that an untrained
network cannot overflow ``exp``; encodings of real boxes never come near it.

Matching (LiDAR-RCNN relabels its proposals by 3D IoU the same way)
-------------------------------------------------------------------
Every proposal is matched to the valid GT box of its scene with the highest exact 3D IoU
(:func:`mtc.geometry.box3d_iou`; ties: the lower GT index). A proposal whose IoU is at least
``positive_iou`` is **positive**: it gets the GT's class and the residuals to it. All others are
**negative**: they get the background class (index ``C``, after the C object classes; the class
head has ``C + 1`` outputs) and no box target. Every proposal gets the IoU target of Eq. 6 from
its best IoU (0 in a scene without GT). Targets are computed without autograd: the Refiner's loss
reaches the Proposer only through the point features (§3.4), not through its own targets.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ..geometry import BOX_DIM, box3d_iou, from_box_frame, limit_period, to_box_frame

RESIDUAL_DIM = 7
MAX_LOG_SIZE_RESIDUAL = math.log(100.0)
# Eq. 6: y = min(1, max(0, 2 IoU - 0.3)).
IOU_TARGET_SCALE = 2.0
IOU_TARGET_OFFSET = 0.3


def _check_box_pair(boxes: torch.Tensor, proposals: torch.Tensor, name: str) -> None:
    if boxes.shape[-1] != BOX_DIM or proposals.shape[-1] != BOX_DIM:
        raise ValueError(f"{name}: boxes and proposals must end in {BOX_DIM} ([x, y, z, dx, dy, dz, yaw]); got "
                         f"{tuple(boxes.shape)} and {tuple(proposals.shape)}")


def heading_residual(yaw: torch.Tensor, proposal_yaw: torch.Tensor) -> torch.Tensor:
    """``yaw - proposal_yaw`` modulo pi, in [-pi/2, pi/2): the turn to the nearer equivalent heading."""
    return limit_period(yaw - proposal_yaw, 0.5, math.pi)


def encode_residuals(boxes: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
    """(..., 7) boxes relative to (..., 7) proposals -> (..., 7) residuals (module doc). Sizes must be > 0."""
    _check_box_pair(boxes, proposals, "encode_residuals")
    sizes = proposals[..., 3:6]
    centre = to_box_frame(boxes[..., None, 0:3], proposals)[..., 0, :]
    return torch.cat([centre / sizes, torch.log(boxes[..., 3:6] / sizes),
                      heading_residual(boxes[..., 6:7], proposals[..., 6:7])], -1)


def decode_residuals(residuals: torch.Tensor, proposals: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`encode_residuals`: (..., 7) residuals on (..., 7) proposals -> (..., 7) boxes.

    Yaw comes back in [-pi, pi); log-size residuals are clamped to +-``MAX_LOG_SIZE_RESIDUAL``.
    """
    _check_box_pair(residuals, proposals, "decode_residuals")
    sizes = proposals[..., 3:6]
    centre = from_box_frame((residuals[..., None, 0:3] * sizes[..., None, :]), proposals)[..., 0, :]
    new_sizes = sizes * torch.exp(residuals[..., 3:6].clamp(-MAX_LOG_SIZE_RESIDUAL, MAX_LOG_SIZE_RESIDUAL))
    yaw = limit_period(proposals[..., 6:7] + residuals[..., 6:7])
    return torch.cat([centre, new_sizes, yaw], -1)


def iou_target(iou: torch.Tensor) -> torch.Tensor:
    """Eq. 6: the normalised IoU ``y = min(1, max(0, 2 IoU - 0.3))`` the IoU branch regresses."""
    return (IOU_TARGET_SCALE * iou - IOU_TARGET_OFFSET).clamp(0.0, 1.0)


class RefinerTargets(NamedTuple):
    """Per proposal, (B, K) unless noted.

    ``matched_index``: the matched GT box (0 where the scene has none); ``matched_iou``: its 3D IoU
    (0 where none); ``positive``: ``matched_iou >= positive_iou``; ``class_target``: the GT class of
    positives, ``num_classes`` (background) otherwise; ``residual_target`` (B, K, 7): residuals to the
    matched GT for positives, zeros otherwise; ``iou_target``: Eq. 6 of ``matched_iou``.
    """

    matched_index: torch.Tensor
    matched_iou: torch.Tensor
    positive: torch.Tensor
    class_target: torch.Tensor
    residual_target: torch.Tensor
    iou_target: torch.Tensor


@torch.no_grad()
def refiner_targets(proposals: torch.Tensor, gt_boxes: torch.Tensor, gt_labels: torch.Tensor, gt_valid: torch.Tensor,
                    num_classes: int, positive_iou: float) -> RefinerTargets:
    """Match (B, K, 7) proposals to the (B, M, 7) GT of their scenes and build every target (module doc).

    ``gt_labels`` (B, M) are class indices in [0, num_classes), ``gt_valid`` (B, M) marks real boxes.
    Proposal sizes must be positive (VoteNet's are clamped to >= 1e-3).
    """
    batch, num_proposals = proposals.shape[:2]
    if proposals.dim() != 3 or proposals.shape[-1] != BOX_DIM:
        raise ValueError(f"refiner_targets: proposals must be (B, K, 7), got {tuple(proposals.shape)}")
    if gt_boxes.dim() != 3 or gt_boxes.shape[0] != batch or gt_boxes.shape[-1] != BOX_DIM:
        raise ValueError(f"refiner_targets: gt_boxes must be (B, M, 7) with B = {batch}, got {tuple(gt_boxes.shape)}")
    if tuple(gt_labels.shape) != tuple(gt_boxes.shape[:2]) or tuple(gt_valid.shape) != tuple(gt_boxes.shape[:2]):
        raise ValueError(f"refiner_targets: gt_labels {tuple(gt_labels.shape)} and gt_valid {tuple(gt_valid.shape)} "
                         f"must be (B, M) = {tuple(gt_boxes.shape[:2])}")
    labels_in_use = gt_labels[gt_valid]
    if labels_in_use.numel() and (int(labels_in_use.min()) < 0 or int(labels_in_use.max()) >= num_classes):
        raise ValueError(f"refiner_targets: gt_labels of valid boxes must be in [0, {num_classes}), got "
                         f"[{int(labels_in_use.min())}, {int(labels_in_use.max())}]")
    proposals = proposals.detach()
    dtype = proposals.dtype
    if gt_boxes.shape[1] == 0:
        matched_iou = proposals.new_zeros(batch, num_proposals)
        matched_index = torch.zeros(batch, num_proposals, dtype=torch.long, device=proposals.device)
    else:
        # Padding GT boxes are zeros; give them a harmless size so the IoU's validation passes, then mask.
        safe_gt = torch.where(gt_valid[..., None], gt_boxes.to(dtype), torch.ones_like(gt_boxes, dtype=dtype))
        iou = box3d_iou(proposals, safe_gt).to(dtype)  # (B, K, M)
        iou = iou.masked_fill(~gt_valid[:, None, :], -1.0)
        matched_iou, matched_index = iou.max(-1)  # max returns the first maximal index
        matched_iou = matched_iou.clamp_min(0.0)  # scenes without valid GT: -1 -> 0
    positive = matched_iou >= positive_iou
    if gt_boxes.shape[1] == 0:
        matched_boxes = proposals
        matched_labels = torch.full((batch, num_proposals), num_classes, dtype=torch.long, device=proposals.device)
    else:
        matched_boxes = torch.gather(gt_boxes.to(dtype), 1, matched_index[..., None].expand(-1, -1, BOX_DIM))
        matched_labels = torch.gather(gt_labels.long(), 1, matched_index)
    class_target = torch.where(positive, matched_labels, torch.full_like(matched_labels, num_classes))
    # Negatives are encoded against themselves (residual 0): their matched box may be padding.
    residual_target = encode_residuals(torch.where(positive[..., None], matched_boxes, proposals), proposals)
    return RefinerTargets(matched_index, matched_iou, positive, class_target, residual_target, iou_target(matched_iou))

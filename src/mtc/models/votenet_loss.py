"""VoteNet's training loss (the paper's Eq. 2), following VoteNet's ``loss_helper.py`` for SUN RGB-D.

``L_rpn = L_vote + 0.5 L_objectness + L_box + 0.1 L_sem``, then x10 (VoteNet scales the sum);
``L_box = L_centre + 0.1 L_heading_cls + L_heading_res + 0.1 L_size_cls + L_size_res``.

Targets:

* **votes** -- a seed inside a GT box votes for that box's centre; a seed inside several keeps up
  to ``max_votes_per_seed`` (3, as VoteNet's SUN RGB-D data) and is charged the L1 distance to the
  nearest of them; seeds in no box are not charged. The 3 are the first in box order; VoteNet's data
  keeps the first two and the last (its third slot is overwritten by every later box), which differs
  only for a seed inside four or more boxes (2 of 3,072 seeds of a real scene, vote loss 1.9e-4).
* **objectness** -- a proposal whose aggregated vote lies within 0.3 m of a GT centre is positive,
  beyond 0.6 m negative, in between ignored; class weights 0.2 / 0.8.
* **assignment** -- each proposal is matched to the GT box whose centre is nearest its aggregated
  vote; heading, size and class targets come from that box. Padded GT boxes never match
  (VoteNet pads with zeros at the origin; we exclude them, which only differs when an object sits
  at the camera). A batch with no GT box at all (M = 0) is all negatives.
* **centre** -- squared distance from each positive proposal's centre to the nearest GT centre,
  plus from each GT centre to the nearest predicted centre (a chamfer loss).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import points_in_boxes
from .box_coder import BoxCoder


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    # where, not a product: unmasked entries may be inf (distance to no GT box at all).
    return torch.where(mask, values, torch.zeros_like(values)).sum() / (mask.sum().to(values.dtype) + 1e-6)


def nearest(a: torch.Tensor, b: torch.Tensor, b_valid: torch.Tensor | None = None):
    """For (B, N, 3) ``a`` and (B, M, 3) ``b``: squared distance and index of the nearest ``b`` to
    each ``a``, and squared distance from each ``b`` to the nearest ``a``.

    Summed squared differences, as VoteNet's ``nn_distance``: ``torch.cdist`` takes the
    ``|a|^2 + |b|^2 - 2ab`` route for 25+ points, off by ~5 % at millimetres in a room-sized scene
    and clamped to 0 (no gradient) for the closest pairs."""
    distance = (a[:, :, None, :] - b[:, None, :, :]).square().sum(-1)  # (B, N, M)
    if b_valid is not None:
        distance = distance.masked_fill(~b_valid[:, None, :], float("inf"))
    a_to_b, index = distance.min(-1)
    b_to_a = distance.min(1).values if distance.shape[1] else torch.zeros_like(b[..., 0])
    return a_to_b, index, b_to_a


class VoteNetLoss(nn.Module):
    def __init__(self, box_coder: BoxCoder | None = None, near_threshold: float = 0.3, far_threshold: float = 0.6,
                 objectness_class_weights: tuple[float, float] = (0.2, 0.8), max_votes_per_seed: int = 3,
                 vote_weight: float = 1.0, objectness_weight: float = 0.5, box_weight: float = 1.0,
                 semantic_weight: float = 0.1, loss_scale: float = 10.0):
        super().__init__()
        self.box_coder = box_coder or BoxCoder()
        self.near_threshold = near_threshold
        self.far_threshold = far_threshold
        self.register_buffer("objectness_class_weights", torch.tensor(objectness_class_weights), persistent=False)
        self.max_votes_per_seed = max_votes_per_seed
        self.weights = dict(vote=vote_weight, objectness=objectness_weight, box=box_weight, semantic=semantic_weight)
        self.loss_scale = loss_scale

    def vote_loss(self, seed_xyz, vote_xyz, gt_boxes, gt_valid) -> torch.Tensor:
        inside = points_in_boxes(seed_xyz.detach(), gt_boxes.detach()) & gt_valid[:, None, :]  # (B, S, M)
        has_object = inside.any(-1)
        # Up to max_votes_per_seed containing boxes per seed, in box order; empty slots repeat the first.
        order = torch.arange(inside.shape[-1], device=inside.device).expand_as(inside)
        ranked = torch.where(inside, order, inside.shape[-1] + order).argsort(-1)[..., : self.max_votes_per_seed]
        count = inside.sum(-1, keepdim=True).clamp_min(1)
        slot = torch.arange(ranked.shape[-1], device=ranked.device)
        ranked = torch.where(slot < count, ranked, ranked[..., :1])
        centres = torch.gather(gt_boxes[..., :3][:, None].expand(-1, seed_xyz.shape[1], -1, -1), 2,
                               ranked[..., None].expand(-1, -1, -1, 3))  # (B, S, V, 3)
        # Each seed's vote_factor votes (seed-major, as VotingModule lays them out) against its
        # targets: the L1 distance of the nearest (vote, target) pair, VoteNet's min over both.
        votes = vote_xyz.reshape(*seed_xyz.shape[:2], -1, 1, 3)  # (B, S, F, 1, 3)
        distance = (votes - centres[:, :, None]).abs().sum(-1).flatten(-2).min(-1).values
        return _masked_mean(distance, has_object)

    def forward(self, prediction: dict[str, torch.Tensor], gt_boxes: torch.Tensor, gt_labels: torch.Tensor,
                gt_valid: torch.Tensor) -> dict[str, torch.Tensor]:
        coder = self.box_coder
        if gt_boxes.shape[1] == 0:
            # No scene of the batch holds a box (collate pads to the batch's largest count, here 0):
            # one padded box, never valid, gives every term its no-object value -- all proposals
            # negative, no vote or box targets -- where the reductions over M would have nothing to
            # reduce. VoteNet always pads to 64 boxes.
            gt_boxes = gt_boxes.new_zeros(gt_boxes.shape[0], 1, gt_boxes.shape[-1])
            gt_labels = gt_labels.new_full((gt_labels.shape[0], 1), -1)
            gt_valid = gt_valid.new_zeros(gt_valid.shape[0], 1)
        vote = self.vote_loss(prediction["seed_xyz"], prediction["vote_xyz"], gt_boxes, gt_valid)

        # Objectness from the distance of each aggregated vote to the nearest GT centre.
        gt_centres = gt_boxes[..., :3]
        aggregated_sq, assignment, _ = nearest(prediction["aggregated_xyz"], gt_centres, gt_valid)
        aggregated_distance = torch.sqrt(aggregated_sq + 1e-6)
        positive = aggregated_distance < self.near_threshold
        counted = positive | (aggregated_distance > self.far_threshold)
        objectness_ce = F.cross_entropy(prediction["objectness_logits"].transpose(1, 2), positive.long(),
                                        weight=self.objectness_class_weights.to(gt_boxes.dtype), reduction="none")
        objectness = _masked_mean(objectness_ce, counted)

        # Centre: chamfer between predicted centres (positives) and GT centres.
        centre_to_gt, _, gt_to_centre = nearest(prediction["centre"], gt_centres, gt_valid)
        gt_to_centre = torch.where(gt_valid, gt_to_centre, torch.zeros_like(gt_to_centre))
        centre = _masked_mean(centre_to_gt, positive) + _masked_mean(gt_to_centre, gt_valid)

        # Heading, size and class targets of each proposal's assigned GT box.
        assigned = torch.gather(gt_boxes, 1, assignment[..., None].expand(-1, -1, gt_boxes.shape[-1]))
        assigned_label = torch.gather(gt_labels.clamp_min(0), 1, assignment)
        heading_class, heading_residual = coder.encode_heading(assigned[..., 6])
        heading_cls = _masked_mean(F.cross_entropy(prediction["heading_logits"].transpose(1, 2), heading_class,
                                                   reduction="none"), positive)
        predicted_heading = torch.gather(prediction["heading_residuals_normalised"], -1, heading_class[..., None])[..., 0]
        heading_target = heading_residual / (math.pi / coder.num_heading_bins)
        heading_res = _masked_mean(F.smooth_l1_loss(predicted_heading, heading_target, reduction="none", beta=1.0),
                                   positive)

        size_class = assigned_label  # one size class per semantic class
        size_cls = _masked_mean(F.cross_entropy(prediction["size_logits"].transpose(1, 2), size_class,
                                                reduction="none"), positive)
        mean_size = coder.mean_sizes.to(gt_boxes.dtype)[size_class]
        size_target = coder.encode_size(assigned[..., 3:6], size_class) / mean_size
        b, k = size_class.shape
        predicted_size = torch.gather(prediction["size_residuals_normalised"], 2,
                                      size_class[..., None, None].expand(b, k, 1, 3))[:, :, 0]
        size_res = _masked_mean(F.smooth_l1_loss(predicted_size, size_target, reduction="none", beta=1.0).mean(-1),
                                positive)
        box = centre + 0.1 * heading_cls + heading_res + 0.1 * size_cls + size_res

        semantic = _masked_mean(F.cross_entropy(prediction["class_logits"].transpose(1, 2), assigned_label,
                                                reduction="none"), positive)
        w = self.weights
        total = (w["vote"] * vote + w["objectness"] * objectness + w["box"] * box + w["semantic"] * semantic)
        return {
            "loss": total * self.loss_scale,
            "vote": vote, "objectness": objectness, "box": box, "centre": centre,
            "heading_cls": heading_cls, "heading_res": heading_res, "size_cls": size_cls, "size_res": size_res,
            "semantic": semantic,
            "positive_ratio": positive.float().mean().detach(),
        }

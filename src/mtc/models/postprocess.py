"""From proposals to detections, as VoteNet's ``parse_predictions`` does it for SUN RGB-D evaluation.

Per scene: drop proposals with fewer than ``min_points_in_box`` input points inside (VoteNet's
``remove_empty_box``: 5 keeps a box of 5 points; MMDetection3D's VoteHead keeps only boxes of more
than 5, which is ``min_points_in_box=6`` here), run 3D NMS (per predicted class, on the
axis-aligned extent, IoU 0.25), keep proposals whose objectness exceeds ``score_threshold``, and --
with ``per_class_proposal`` -- emit
each kept box once for every class with score ``objectness x class probability``; otherwise once,
for its most likely class, with score ``objectness``.
"""

from __future__ import annotations

import torch

from ..geometry import boxes_holding_points
from ..geometry.nms import nms_3d, per_class_proposals


class ProposalPostprocess:
    def __init__(self, nms_iou: float = 0.25, nms_mode: str = "axis_aligned", per_class_nms: bool = True,
                 per_class_proposal: bool = True, score_threshold: float = 0.05, min_points_in_box: int = 5):
        if nms_mode not in ("axis_aligned", "rotated"):
            raise ValueError(f"nms_mode must be 'axis_aligned' or 'rotated', got {nms_mode!r}")
        if not 0.0 <= nms_iou <= 1.0:  # else refused only by the first validation's NMS, epochs into a fit
            raise ValueError(f"nms_iou must be in [0, 1], got {nms_iou}")
        self.nms_iou = nms_iou
        self.nms_mode = nms_mode
        self.per_class_nms = per_class_nms
        self.per_class_proposal = per_class_proposal
        self.score_threshold = score_threshold
        self.min_points_in_box = min_points_in_box

    @torch.no_grad()
    def __call__(self, boxes: torch.Tensor, objectness: torch.Tensor, class_probs: torch.Tensor,
                 points: torch.Tensor | None = None) -> list[dict[str, torch.Tensor]]:
        """``boxes`` (B, K, 7), ``objectness`` (B, K), ``class_probs`` (B, K, C), ``points`` (B, N, 3+).

        Returns one dict per scene with ``boxes`` (D, 7), ``scores`` (D,), ``labels`` (D,), on CPU.
        """
        detections = []
        for b in range(boxes.shape[0]):
            scene_boxes, scene_objectness, scene_probs = boxes[b].float(), objectness[b].float(), class_probs[b].float()
            keep = torch.ones(len(scene_boxes), dtype=torch.bool, device=scene_boxes.device)
            if points is not None and self.min_points_in_box > 0:
                keep &= boxes_holding_points(points[b, :, :3].float(), scene_boxes, self.min_points_in_box)
            candidates = keep.nonzero()[:, 0]
            labels = scene_probs.argmax(-1)
            picked = nms_3d(scene_boxes[candidates], scene_objectness[candidates],
                            labels[candidates] if self.per_class_nms else None,
                            iou_threshold=self.nms_iou, mode=self.nms_mode)
            kept = candidates[picked]
            if self.per_class_proposal:
                out_boxes, out_scores, out_labels = per_class_proposals(
                    scene_boxes, scene_objectness, scene_probs, keep=kept, score_threshold=self.score_threshold)
            else:
                kept = kept[scene_objectness[kept] > self.score_threshold]
                out_boxes, out_scores, out_labels = scene_boxes[kept], scene_objectness[kept], labels[kept]
            detections.append({"boxes": out_boxes.cpu(), "scores": out_scores.cpu(), "labels": out_labels.cpu()})
        return detections

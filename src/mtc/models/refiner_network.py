"""The Refiner's PointNet (paper §3.4): per-RoI point features -> box residuals, class, IoU estimate.

Layout (LiDAR-RCNN's ``PointNet``, at the widths of the MTC-RCNN brief)::

    (R, n, F) point features
      -> [BatchNorm over F]                   input_norm; the raw features mix metres and probabilities
                                              (input_norm=geometric: over the 9 geometric ones only)
      -> shared MLP  point_mlp = [128, 128, 1024]   1x1 Conv1d + BatchNorm (+ ReLU, except the last layer)
      -> max pool over the n points
      -> shared FC   fc = [512, 512]                Linear + ReLU
      -> three heads, each  Linear(head_channels) + ReLU -> Dropout(dropout) -> Linear:
             box residuals (7), class logits (C + 1: C classes, then background), IoU logit (1)

Design choices:

* **BatchNorm in the point MLP**, as PointNet and LiDAR-RCNN: its statistics are taken over every
  point of every RoI of the batch, thousands of samples even for one proposal. The last point layer
  has no ReLU before the max pool (LiDAR-RCNN: "should not put a relu"), so pooled features can be
  negative.
* **Input BatchNorm** (LiDAR-RCNN's ``pre_bn``) puts metres and probabilities on one scale. A fused
  class probability that is nearly constant over the batch's points -- an object class's of weak 2D
  maps: variances 0.00007-0.017 in the CPU benchmark's 3d2d3d -- is then scaled up by 8 to 110, its
  noise included (docs/results.md, "Why the fused Refiner is below its own Proposer").
  ``input_norm=geometric`` normalises the 9 geometric features and passes the fused ones on raw
  (an ablation; the default normalises all, as LiDAR-RCNN).
* **No normalisation in the FC layers and heads**: the number of non-empty RoIs in a batch varies and
  can be 1, where BatchNorm over RoIs is undefined in training.
* **Dropout 0.1 before the output layer of each head** (supplement: "before each box parameter
  prediction head in the second stage 3D model").
* The residual output layer starts near zero (normal, std 0.001; bias 0 -- Detectron's box
  regressor init), so a fresh Refiner returns its proposals almost unchanged and does not disturb
  the Proposer it is trained with.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ..checks import whole_number
from ..data.classes import NUM_CLASSES
from ..geometry import GEOMETRIC_FEATURE_DIM
from .refiner_targets import RESIDUAL_DIM


def _head(in_channels: int, hidden: int, out_channels: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                         nn.Linear(hidden, out_channels))


class RefinerPointNet(nn.Module):
    """Args:
        in_channels: F, the per-point feature width: 9 geometric (+ C = 11 fused class probabilities,
            or + 128 fused DL3 features).
        num_classes: C object classes; the class head predicts C + 1 logits (background last).
        point_mlp: widths of the shared point MLP (the last one is the pooled feature width).
        fc: widths of the shared fully connected layers after the pool.
        head_channels: width of the one hidden layer of each head.
        dropout: rate of the dropout before each head's output layer.
        input_norm: BatchNorm the raw input features first: True (all of them), ``"geometric"`` (the
            first 9, the geometric ones; the fused channels after them pass raw) or False.
    """

    def __init__(self, in_channels: int = GEOMETRIC_FEATURE_DIM, num_classes: int = NUM_CLASSES,
                 point_mlp: Sequence[int] = (128, 128, 1024), fc: Sequence[int] = (512, 512),
                 head_channels: int = 512, dropout: float = 0.1, input_norm: bool | str = True):
        super().__init__()
        whole_number(in_channels, "RefinerPointNet: in_channels", 1)
        whole_number(num_classes, "RefinerPointNet: num_classes", 1)
        if not point_mlp or not fc:
            raise ValueError("RefinerPointNet: point_mlp and fc need at least one layer each")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"RefinerPointNet: dropout must be in [0, 1), got {dropout}")
        self.in_channels = int(in_channels)
        self.num_classes = int(num_classes)
        if not (isinstance(input_norm, bool) or input_norm == "geometric"):
            raise ValueError(f"RefinerPointNet: input_norm must be true, false or 'geometric', got {input_norm!r}")
        if input_norm == "geometric" and self.in_channels < GEOMETRIC_FEATURE_DIM:
            raise ValueError(f"RefinerPointNet: input_norm='geometric' normalises the {GEOMETRIC_FEATURE_DIM} geometric "
                             f"features, but in_channels={self.in_channels}")
        # The leading channels the input BatchNorm covers; the rest pass on raw.
        if input_norm == "geometric":
            self.normalised_channels = GEOMETRIC_FEATURE_DIM
        else:
            self.normalised_channels = self.in_channels if input_norm else 0
        self.input_norm = nn.BatchNorm1d(self.normalised_channels) if self.normalised_channels else nn.Identity()
        layers: list[nn.Module] = []
        width = self.in_channels
        for index, out in enumerate(point_mlp):
            layers += [nn.Conv1d(width, int(out), 1, bias=False), nn.BatchNorm1d(int(out))]
            if index < len(point_mlp) - 1:
                layers.append(nn.ReLU(inplace=True))
            width = int(out)
        self.point_mlp = nn.Sequential(*layers)
        shared: list[nn.Module] = []
        for out in fc:
            shared += [nn.Linear(width, int(out)), nn.ReLU(inplace=True)]
            width = int(out)
        self.shared = nn.Sequential(*shared)
        self.box_head = _head(width, head_channels, RESIDUAL_DIM, dropout)
        self.class_head = _head(width, head_channels, self.num_classes + 1, dropout)
        self.iou_head = _head(width, head_channels, 1, dropout)
        nn.init.normal_(self.box_head[-1].weight, std=0.001)
        nn.init.zeros_(self.box_head[-1].bias)

    def forward(self, features: torch.Tensor) -> dict[str, torch.Tensor]:
        """(R, n, F) features of R RoIs of n points -> ``residuals`` (R, 7), ``class_logits`` (R, C + 1),
        ``iou_logits`` (R,)."""
        if features.dim() != 3 or features.shape[-1] != self.in_channels:
            raise ValueError(f"RefinerPointNet expects (R, n, {self.in_channels}) point features, got "
                             f"{tuple(features.shape)}")
        x = features.transpose(1, 2)  # (R, F, n)
        if 0 < self.normalised_channels < self.in_channels:
            x = torch.cat([self.input_norm(x[:, :self.normalised_channels]), x[:, self.normalised_channels:]], 1)
        else:
            x = self.input_norm(x)
        x = self.point_mlp(x)  # (R, width, n)
        pooled = self.shared(x.amax(-1))
        return {"residuals": self.box_head(pooled), "class_logits": self.class_head(pooled),
                "iou_logits": self.iou_head(pooled)[:, 0]}

"""VoteNet's box parameterisation: heading bins + residuals, size classes (class mean sizes) + residuals.

Encoding a box of the project's convention ``[x, y, z, dx, dy, dz, yaw]``:

* heading: ``num_heading_bins`` (12) bins over [0, 2pi) centred at ``k * 2pi / num_bins``; the class is the
  bin the yaw falls in and the residual is the offset from the bin centre, in
  ``[-pi / num_bins, pi / num_bins)``. Decoding is ``class * bin_width + residual``.
* size: one size class per semantic class, anchored at that class's mean size
  (:data:`mtc.data.classes.MEAN_SIZES`); the residual is ``size - mean_size[class]``.

VoteNet's networks predict residuals *normalised* by the bin width and by the mean size; the
coder converts both ways.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..data.classes import MEAN_SIZES


class BoxCoder(nn.Module):
    def __init__(self, num_heading_bins: int = 12, mean_sizes=None):
        super().__init__()
        self.num_heading_bins = int(num_heading_bins)
        sizes = torch.as_tensor(MEAN_SIZES if mean_sizes is None else mean_sizes, dtype=torch.float32)
        if sizes.ndim != 2 or sizes.shape[1] != 3:
            raise ValueError(f"mean_sizes must be (num_size_classes, 3), got {tuple(sizes.shape)}")
        self.register_buffer("mean_sizes", sizes, persistent=False)

    @property
    def num_size_classes(self) -> int:
        return int(self.mean_sizes.shape[0])

    @property
    def heading_bin_width(self) -> float:
        return 2 * math.pi / self.num_heading_bins

    def encode_heading(self, yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """yaw (...) -> (bin class (...) int64, residual (...) in radians)."""
        width = self.heading_bin_width
        shifted = torch.remainder(yaw + width / 2, 2 * math.pi)
        bin_class = torch.clamp((shifted / width).floor().long(), 0, self.num_heading_bins - 1)
        residual = shifted - (bin_class.to(yaw.dtype) * width + width / 2)
        return bin_class, residual

    def decode_heading(self, bin_class: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        yaw = bin_class.to(residual.dtype) * self.heading_bin_width + residual
        return torch.remainder(yaw + math.pi, 2 * math.pi) - math.pi  # into [-pi, pi)

    def encode_size(self, sizes: torch.Tensor, size_class: torch.Tensor) -> torch.Tensor:
        """(..., 3) sizes and their size class -> (..., 3) residuals in metres."""
        return sizes - self.mean_sizes.to(sizes.dtype)[size_class]

    def decode_size(self, size_class: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return self.mean_sizes.to(residual.dtype)[size_class] + residual

"""2D-to-3D fusion at the points: PointPainting in the graph, and the sample-level fusion dropout.

The DataModule paints points from the painter cache (precomputed class probabilities at each point's
native pixel, :mod:`mtc.data.painter_cache`). Inside a cascade the points are *re*painted from the
2D predictions of the batch itself -- in the recursion of §3.5 the improved Seg3Dto2D predictions of
one pass paint the points of the next -- with :func:`paint_points`.

Sampling convention: the probability map covers the batch's (padded) image; a point's exact pixel
``(u, v)`` (0-based, pixel centres at integers: :mod:`mtc.data.batch`) is sampled bilinearly, edge
pixels extending to the border (``grid_sample`` with ``align_corners=False`` and border padding), the
same convention the painter cache's reader uses at native resolution.

Sample-level fusion dropout (supplement: "for each batch, the 2D segmentation predictions for half of
the samples are not fused into 3D"): :func:`fusion_dropout_mask` zeroes the 2D features of exactly
``floor(rate * B)`` scenes of the batch, chosen uniformly at random, plus one more with probability
``frac(rate * B)`` -- exactly half of an even batch at the paper's rate 0.5 rather than a coin per
scene, so that every batch trains both ways, and still ``rate`` of the scenes on average for odd B.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..data import batch as keys


def sample_pixel_features(feature_map: torch.Tensor, point_pixels: torch.Tensor, stride: float = 1.0) -> torch.Tensor:
    """(B, C, h, w) map, (B, N, 2) pixels (u, v) of the full-resolution image -> (B, N, C), bilinear.

    ``stride``: how many image pixels one map cell spans (4 for DeepLabV3+'s ``dl3_features``); the
    cell ``(i, j)`` covers the image pixels around ``((j + 0.5) * stride - 0.5, (i + 0.5) * stride - 0.5)``.
    Differentiable with respect to the map.
    """
    if feature_map.dim() != 4 or point_pixels.dim() != 3 or point_pixels.shape[-1] != 2:
        raise ValueError(f"sample_pixel_features: map must be (B, C, h, w) and pixels (B, N, 2), got "
                         f"{tuple(feature_map.shape)} and {tuple(point_pixels.shape)}")
    if feature_map.shape[0] != point_pixels.shape[0]:
        raise ValueError(f"sample_pixel_features: {feature_map.shape[0]} maps for {point_pixels.shape[0]} point sets")
    height, width = feature_map.shape[-2:]
    # Map-cell coordinates, then grid_sample's [-1, 1] (align_corners=False: -1 is the left edge of cell 0).
    cell = (point_pixels.to(feature_map.dtype) + 0.5) / stride
    grid = torch.stack([cell[..., 0] / width, cell[..., 1] / height], -1) * 2 - 1
    sampled = F.grid_sample(feature_map, grid[:, :, None, :], mode="bilinear", padding_mode="border",
                            align_corners=False)  # (B, C, N, 1)
    return sampled[..., 0].transpose(1, 2)


def paint_points(points: torch.Tensor, point_pixels: torch.Tensor, probabilities: torch.Tensor) -> torch.Tensor:
    """(B, N, 4 + P) points with their P painted channels replaced by ``probabilities`` (B, P', H, W)
    sampled at their pixels: the result has 4 + P' channels (xyz, height, the new paint)."""
    base = points[..., :keys.POINT_BASE_CHANNELS]
    return torch.cat([base, sample_pixel_features(probabilities, point_pixels).to(points.dtype)], -1)


def fusion_dropout_mask(batch_size: int, rate: float, generator: torch.Generator | None = None,
                        device: torch.device | str | None = None) -> torch.Tensor:
    """(B,) bool, True for the scenes whose 2D features ARE fused (the module doc gives the rule)."""
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"fusion dropout rate must be in [0, 1], got {rate}")
    source = generator.device if generator is not None else "cpu"
    expected = rate * batch_size
    dropped = int(math.floor(expected))
    if expected > dropped and torch.rand((), generator=generator, device=source).item() < expected - dropped:
        dropped += 1
    fused = torch.ones(batch_size, dtype=torch.bool)
    if dropped:
        fused[torch.randperm(batch_size, generator=generator, device=source)[:dropped].cpu()] = False
    return fused.to(device) if device is not None else fused

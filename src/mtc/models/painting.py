"""2D-to-3D fusion at the points: PointPainting in the graph, and the sample-level fusion dropout.

The DataModule paints points from the painter cache (precomputed class probabilities at each point's
native pixel, :mod:`mtc.data.painter_cache`). Inside a cascade the points are *re*painted from the
2D predictions of the batch itself -- in the recursion of §3.5 the improved Seg3Dto2D predictions of
one pass paint the points of the next -- with :func:`paint_points`.

2D values at the points (:func:`nearest_pixel_values`, :func:`bilinear_pixel_values`): a point is
**on the image** when its exact pixel (u, v) (``point_pixels``, 0-based, pixel [row, col] centred at
(col, row)) rounded to the nearest pixel -- ``torch.round``, as :mod:`mtc.models.fusion`
-- lies in ``0 <= u < W, 0 <= v < H``. Points off the image read zeros from every map.
Full-resolution maps (class probabilities) are read at that nearest pixel. Coarser maps (the DL3
features, stride 4) are interpolated bilinearly at the exact (u, v) with the convention of
``F.interpolate(..., align_corners=False)`` onto the full image -- the one that turns DL3's stride-4
logits into its full-size logits -- so a 1x1 classifier of the sampled features equals the DL3
logits at that pixel; outside the outermost cell centres the border value is held (as ``interpolate``).
:func:`paint_points` reads class probabilities of the batch image bilinearly (the painter cache's
reader does the same at native resolution); the Refiner reads them at the nearest pixel.

Sample-level fusion dropout (supplement: "for each batch, the 2D segmentation predictions for half of
the samples are not fused into 3D"): :func:`fusion_dropout_mask` zeroes the 2D features of exactly
``floor(rate * B)`` scenes of the batch, chosen uniformly at random, plus one more with probability
``frac(rate * B)`` -- exactly half of an even batch at the paper's rate 0.5 rather than a coin per
scene, so that every batch trains both ways, and still ``rate`` of the scenes on average for odd B.
"""

from __future__ import annotations

import math

import torch

from ..data import batch as keys
from .deterministic import grid_sample_bilinear_border


def paint_points(points: torch.Tensor, point_pixels: torch.Tensor, probabilities: torch.Tensor) -> torch.Tensor:
    """(B, N, 4 + P) points with their P painted channels replaced by ``probabilities`` (B, P', H, W) of
    the batch image, bilinear at their pixels: the result has 4 + P' channels (xyz, height, the new paint)."""
    base = points[..., :keys.POINT_BASE_CHANNELS]
    values = bilinear_pixel_values(probabilities, point_pixels, tuple(probabilities.shape[-2:]))
    return torch.cat([base, values.to(points.dtype)], -1)




def fusion_dropout_mask(batch_size: int, rate: float, generator: torch.Generator | None = None,
                        device: torch.device | str | None = None) -> torch.Tensor:
    """(B,) bool, True for the scenes whose 2D features are fused this step (sample-level fusion dropout).

    Exactly ``floor(rate * B)`` scenes are dropped, plus one more with probability
    ``frac(rate * B)`` -- so with the paper's 0.5 "the 2D predictions for half of the samples are not
    fused" holds exactly for an even batch, and on average for an odd one (a batch of 1 is dropped
    every other step) -- chosen uniformly at random among the B scenes.
    """
    if not 0.0 <= rate <= 1.0:
        raise ValueError(f"fusion dropout rate must be in [0, 1], got {rate}")
    source = generator.device if generator is not None else device
    expected = rate * batch_size
    dropped = math.floor(expected)
    fraction = expected - dropped
    if fraction > 0 and float(torch.rand((), generator=generator, device=source)) < fraction:
        dropped += 1
    order = torch.randperm(batch_size, generator=generator, device=source)
    kept = torch.ones(batch_size, dtype=torch.bool, device=source)
    kept[order[:dropped]] = False
    return kept.to(device)


def on_image(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(..., 2) exact pixels (u, v) -> (...) bool: the nearest pixel lies in the H x W image (NaN: False)."""
    u, v = torch.round(pixels[..., 0]), torch.round(pixels[..., 1])
    return (u >= 0) & (u < width) & (v >= 0) & (v < height)


def nearest_pixel_values(maps: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) maps read at the nearest pixel of (B, N, 2) pixels -> (B, N, C); zeros off the image."""
    batch, channels, height, width = maps.shape
    inside = on_image(pixels, height, width)
    u = torch.round(pixels[..., 0]).nan_to_num(0).clamp(0, width - 1).long()
    v = torch.round(pixels[..., 1]).nan_to_num(0).clamp(0, height - 1).long()
    flat = (v * width + u)[:, None, :].expand(-1, channels, -1)  # (B, C, N)
    values = torch.gather(maps.flatten(2), 2, flat).transpose(1, 2)
    return torch.where(inside[..., None], values, torch.zeros_like(values))


def bilinear_pixel_values(maps: torch.Tensor, pixels: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, C, h, w) maps of an H x W image, bilinear at (B, N, 2) exact pixels -> (B, N, C); zeros off the image.

    ``F.interpolate(maps, (H, W), mode="bilinear", align_corners=False)`` evaluated at (u, v): the map
    spans the image edge to edge, so its cell j is centred at image pixel ``(j + 0.5) W / w - 0.5``.
    """
    height, width = image_hw
    inside = on_image(pixels, height, width)
    safe = pixels.nan_to_num(0.0)
    grid = torch.stack([(safe[..., 0] + 0.5) / width * 2 - 1, (safe[..., 1] + 0.5) / height * 2 - 1], -1)
    values = grid_sample_bilinear_border(maps, grid[:, :, None, :].to(maps.dtype))[..., 0].transpose(1, 2)  # (B, N, C)
    return torch.where(inside[..., None], values, torch.zeros_like(values))

"""The Refiner's point side (paper §3.4): the points drawn per RoI.

Sampling per RoI (:func:`sample_roi_points`)
--------------------------------------------
For every (scene, box) the points inside the box (faces included, :func:`mtc.geometry.points_in_boxes`)
are drawn, ``n`` per box:

* at least ``n`` inside: ``n`` distinct points, a uniformly random subset. Each scene draws one random
  permutation of its points (:func:`mtc.models.fusion.sampling_priorities`, as the 3D-to-2D fusion
  does) and a box takes its ``n`` inside points of lowest priority;
* ``0 < c < n`` inside: every one of the ``c`` points once, and the other ``n - c`` slots drawn
  uniformly **with replacement** among them (LiDAR-RCNN always draws with replacement; taking all
  points first keeps every one of them);
* none inside: ``count == 0``; the indices are 0 and must be ignored (the Refiner gives such a RoI
  zero features and does not run the network on it).

Vectorised over (B, K): one sort of the (scene, box, priority) keys of all inside pairs, no loop
over boxes (the containment test runs scene by scene, to use :func:`points_in_boxes`' compiled CPU
kernel). Deterministic given ``generator``; without autograd (a selection).

The 2D values read at the sampled points: :mod:`mtc.models.painting`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..geometry import points_in_boxes
from .fusion import sampling_priorities


class RoISample(NamedTuple):
    """``index`` (B, K, n) int64 into the scene's N points; ``count`` (B, K) int64 points inside each box."""

    index: torch.Tensor
    count: torch.Tensor


def _uniform(shape: tuple[int, ...], generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
    # Drawn on the generator's device, so a CPU generator gives the same draws for inputs on any device.
    source = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, device=source).to(device)


@torch.no_grad()
def sample_roi_points(points_xyz: torch.Tensor, boxes: torch.Tensor, num_samples: int,
                      generator: torch.Generator | None = None) -> RoISample:
    """``num_samples`` points per box (module doc): (B, N, 3+) points, (B, K, 7) boxes -> :class:`RoISample`."""
    if not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"sample_roi_points: num_samples must be a positive integer, got {num_samples!r}")
    batch, num_points = points_xyz.shape[:2]
    num_boxes = boxes.shape[1]
    device = points_xyz.device
    index = torch.zeros(batch, num_boxes, num_samples, dtype=torch.long, device=device)
    count = torch.zeros(batch, num_boxes, dtype=torch.long, device=device)
    if batch == 0 or num_boxes == 0 or num_points == 0:
        return RoISample(index, count)
    priority = sampling_priorities(batch, num_points, generator, device)  # (B, N)
    xyz = points_xyz[..., :3]
    inside = torch.stack([points_in_boxes(xyz[b], boxes[b]).to(device) for b in range(batch)])  # (B, N, K)
    scene, point, box = inside.nonzero(as_tuple=True)
    group = scene * num_boxes + box
    # Priorities are a permutation per scene: the keys are unique, the order total.
    order = torch.argsort(group * num_points + priority[scene, point])
    point, group = point[order], group[order]
    count = torch.bincount(group, minlength=batch * num_boxes)  # (B K)
    start = torch.cumsum(count, 0) - count
    slot = torch.arange(num_samples, device=device)
    replacement = (_uniform((batch * num_boxes, num_samples), generator, device) * count[:, None]).long()
    replacement = torch.minimum(replacement, (count[:, None] - 1).clamp_min(0))  # rand < 1, but be exact
    within = torch.where(slot < count[:, None], slot, replacement)
    if len(point):
        entry = (start[:, None] + within).clamp_max(len(point) - 1)  # empty boxes: any entry, zeroed below
        index = torch.where(count[:, None] > 0, point[entry], 0).view(batch, num_boxes, num_samples)
    return RoISample(index, count.view(batch, num_boxes))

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
over boxes (the containment test runs scene by scene). On CPU the same selection is one compiled
pass per box over the scene's points in priority order (:func:`mtc.geometry.first_points_in_boxes`;
8 scenes x 20k points x 256 RoIs: 1.6x faster on one thread, 2.3x on two, scripts/perf_baseline.py);
the tests hold the two paths equal.
Deterministic given ``generator``; without autograd (a selection).

The 2D values read at the sampled points: :mod:`mtc.models.painting`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from ..checks import is_whole_number
from ..geometry import first_points_in_boxes, points_in_boxes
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
    if not is_whole_number(num_samples, 1):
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
    ranked_inside = _ranked_inside_cpu if device.type == "cpu" and boxes.device.type == "cpu" else _ranked_inside
    ranked, count = ranked_inside(xyz, boxes, priority, num_samples)  # (B K, n), (B K)
    slot = torch.arange(num_samples, device=device)
    replacement = (_uniform((batch * num_boxes, num_samples), generator, device) * count[:, None]).long()
    replacement = torch.minimum(replacement, (count[:, None] - 1).clamp_min(0))  # rand < 1, but be exact
    within = torch.where(slot < count[:, None], slot, replacement)  # < min(count, n) where count > 0
    index = torch.where(count[:, None] > 0, ranked.gather(1, within), 0).view(batch, num_boxes, num_samples)
    return RoISample(index, count.view(batch, num_boxes))


def _ranked_inside(xyz: torch.Tensor, boxes: torch.Tensor, priority: torch.Tensor,
                   num_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(ranked (B K, n): the r-th point of lowest priority inside each box, for r < min(count, n) --
    anything beyond; count (B K,) points inside each box). Any device: one sort of the inside pairs."""
    batch, num_points = xyz.shape[:2]
    num_boxes, device = boxes.shape[1], xyz.device
    inside = torch.stack([points_in_boxes(xyz[b], boxes[b]).to(device) for b in range(batch)])  # (B, N, K)
    scene, point, box = inside.nonzero(as_tuple=True)
    group = scene * num_boxes + box
    # Priorities are a permutation per scene: the keys are unique, the order total.
    order = torch.argsort(group * num_points + priority[scene, point])
    point, group = point[order], group[order]
    count = torch.bincount(group, minlength=batch * num_boxes)  # (B K)
    if not len(point):
        return torch.zeros(batch * num_boxes, num_samples, dtype=torch.long, device=device), count
    start = torch.cumsum(count, 0) - count
    entry = (start[:, None] + torch.arange(num_samples, device=device)).clamp_max(len(point) - 1)
    return point[entry], count


def _ranked_inside_cpu(xyz: torch.Tensor, boxes: torch.Tensor, priority: torch.Tensor,
                       num_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_ranked_inside` on CPU, equal to it entry for entry where it is defined: each scene's
    points in priority order, then per box a compiled pass that keeps its first ``n`` inside points
    (:func:`mtc.geometry.first_points_in_boxes`) -- no (N, K) matrix and no sort of the inside pairs.
    Scenes run in parallel on the ops thread pool (the kernel releases the GIL)."""
    from ..ops.sampling import run_tasks

    batch, num_points = xyz.shape[:2]
    per_scene: list = [None] * batch

    # Each task returns new tensors and the caller stacks them: the pool's threads do not inherit
    # torch's inference mode (nor grad mode), so writing into a tensor made under it would be refused.
    @torch.no_grad()
    def scene(b: int) -> None:
        by_priority = torch.empty_like(priority[b])
        by_priority[priority[b]] = torch.arange(num_points)  # the inverse permutation: rank -> point
        first, inside = first_points_in_boxes(xyz[b, by_priority], boxes[b], num_samples)
        per_scene[b] = (by_priority[first.clamp_min(0)], inside)  # entries past the count: any point, never used

    run_tasks([functools.partial(scene, b) for b in range(batch)])
    ranked = torch.stack([first for first, _ in per_scene])  # (B, K, n)
    count = torch.stack([inside for _, inside in per_scene])  # (B, K)
    return ranked.view(batch * boxes.shape[1], num_samples), count.view(-1)

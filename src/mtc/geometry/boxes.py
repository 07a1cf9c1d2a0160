"""Oriented 3D boxes in upright depth coordinates.

Box convention (used by every part of mtc: data, fusion, refinement, evaluation)
------------------------------------------------------------------------------
A box is ``[x, y, z, dx, dy, dz, yaw]``:

* ``x, y, z``   -- centre, in upright depth coordinates (x right, y forward, z up; metres);
* ``dx, dy, dz`` -- *full* sizes: ``dx`` along the heading, ``dy`` across it, ``dz`` vertical;
* ``yaw``        -- heading angle, counter-clockwise from +x about +z (radians).

A point ``p`` has canonical (box-frame) coordinates ``R(yaw)^T (p - centre)``: the box's centre
is the origin, +x points along the heading and +z up, and the box occupies
``|x| <= dx/2, |y| <= dy/2, |z| <= dz/2``. Boxes only rotate about z (SUN RGB-D annotations
are upright), so the vertical extent is ``z +- dz/2`` whatever the yaw.

Corner order (``box_corners``): bottom face first, counter-clockwise seen from above, starting at
the (-x, -y) corner of the box frame, then the top face in the same order::

        7 -------- 6
       /|         /|        z
      4 -------- 5 |        |  y
      | 3 -------|-2        | /
      |/         |/         |/
      0 -------- 1          +---- x   (box frame; x = heading)

Every function takes torch tensors and also accepts numpy arrays (answering in numpy), so the
data pipeline and the networks share one implementation. Leading dimensions broadcast.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, TypeVar

import numpy as np
import torch

from ..checks import is_whole_number

BOX_DIM = 7
GEOMETRIC_FEATURE_DIM = 9

# Sign pattern of the 8 corners in the box frame, in the documented order.
_CORNER_SIGNS = (
    (-1, -1, -1), (1, -1, -1), (1, 1, -1), (-1, 1, -1),
    (-1, -1, 1), (1, -1, 1), (1, 1, 1), (-1, 1, 1),
)
# The 12 edges as pairs of corner indices (bottom ring, top ring, verticals): for wireframes.
BOX_EDGES = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)

F = TypeVar("F", bound=Callable)


def accepts_numpy(fn: F) -> F:
    """Let a torch function take numpy arrays: they go in as tensors and come back as arrays.

    Only positional/keyword *array* arguments are converted; the answer is converted back when
    any input was numpy. Data-loading code calls these with numpy, the networks with tensors.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        used_numpy = False

        def to_tensor(value):
            nonlocal used_numpy
            if isinstance(value, np.ndarray):
                used_numpy = True
                # Not np.ascontiguousarray: it turns 0-d arrays into 1-d ones.
                return torch.from_numpy(value if value.flags.c_contiguous else value.copy())
            return value

        args = tuple(to_tensor(a) for a in args)
        kwargs = {k: to_tensor(v) for k, v in kwargs.items()}
        out = fn(*args, **kwargs)
        if not used_numpy:
            return out
        if isinstance(out, tuple):
            return tuple(o.numpy() if isinstance(o, torch.Tensor) else o for o in out)
        return out.numpy() if isinstance(out, torch.Tensor) else out

    return wrapper  # type: ignore[return-value]


def _check_boxes(boxes: torch.Tensor, name: str = "boxes") -> None:
    if boxes.shape[-1] != BOX_DIM:
        raise ValueError(f"{name} must have a last dimension of {BOX_DIM} "
                         f"([x, y, z, dx, dy, dz, yaw]); got shape {tuple(boxes.shape)}")


def _check_points(points: torch.Tensor, name: str = "points") -> None:
    if points.shape[-1] < 3:
        raise ValueError(f"{name} must have at least 3 channels (x, y, z); got shape {tuple(points.shape)}")


@accepts_numpy
def rotation_z(yaw: torch.Tensor) -> torch.Tensor:
    """(..., ) yaw -> (..., 3, 3) counter-clockwise rotation about +z."""
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([
        torch.stack([cos, -sin, zero], -1),
        torch.stack([sin, cos, zero], -1),
        torch.stack([zero, zero, one], -1),
    ], -2)


@accepts_numpy
def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) boxes -> (..., 8, 3) corners in the documented order."""
    _check_boxes(boxes)
    signs = torch.tensor(_CORNER_SIGNS, dtype=boxes.dtype, device=boxes.device)  # (8, 3)
    local = signs * (boxes[..., None, 3:6] / 2)  # (..., 8, 3)
    cos, sin = torch.cos(boxes[..., 6:7]), torch.sin(boxes[..., 6:7])  # (..., 1)
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return torch.stack([x, y, local[..., 2]], -1) + boxes[..., None, 0:3]


@accepts_numpy
def to_box_frame(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Canonical coordinates of points in boxes.

    ``points`` (..., N, 3+) and ``boxes`` (..., 7) broadcast over the leading dimensions: point n of
    row ``...`` goes into box ``...``. For every point in every box use ``points[None]`` with
    ``boxes[:, None]``... or, cheaper, :func:`points_in_boxes`.
    Returns (..., N, 3).
    """
    _check_points(points)
    _check_boxes(boxes)
    offset = points[..., :3] - boxes[..., None, 0:3]
    cos, sin = torch.cos(boxes[..., None, 6]), torch.sin(boxes[..., None, 6])
    x = offset[..., 0] * cos + offset[..., 1] * sin
    y = -offset[..., 0] * sin + offset[..., 1] * cos
    return torch.stack([x, y, offset[..., 2]], -1)


@accepts_numpy
def from_box_frame(local: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_box_frame`: (..., N, 3) canonical coordinates -> upright depth coordinates."""
    _check_boxes(boxes)
    cos, sin = torch.cos(boxes[..., None, 6]), torch.sin(boxes[..., None, 6])
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return torch.stack([x, y, local[..., 2]], -1) + boxes[..., None, 0:3]


@accepts_numpy
def geometric_features(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """The paper's 9-d point feature g_i for points in their boxes (§3.3).

    Shapes as :func:`to_box_frame`. Returns (..., N, 9)::

        [x, y, z,                       canonical coordinates
         dx/2 - x, dx/2 + x,            distance to the front (+x) and back (-x) face
         dy/2 - y, dy/2 + y,            distance to the left (+y) and right (-y) face
         dz/2 - z, dz/2 + z]            distance to the top (+z) and bottom (-z) face

    Distances are signed: positive inside the box, negative outside, so points of an enlarged
    box keep telling the network where the original faces are. Differentiable in both arguments,
    which is how the Refiner's loss reaches the Proposer through the boxes.
    """
    local = to_box_frame(points, boxes)
    half = boxes[..., None, 3:6] / 2
    return torch.cat([local, half - local, half + local], -1)[..., [0, 1, 2, 3, 6, 4, 7, 5, 8]]


def _in_box_chunk(points: torch.Tensor, boxes: torch.Tensor, eps: float) -> torch.Tensor:
    # points (..., N, 3), boxes (..., M, 7) -> (..., N, M). Laid out as (..., M, N) so the
    # elementwise work runs along the long, contiguous point axis (2x faster than (N, M) on CPU),
    # one coordinate at a time to keep the working set at a few (M, N) arrays; the cheap z test
    # goes first.
    px, py, pz = points[..., None, :, 0], points[..., None, :, 1], points[..., None, :, 2]
    cx, cy, cz = boxes[..., :, None, 0], boxes[..., :, None, 1], boxes[..., :, None, 2]
    cos, sin = torch.cos(boxes[..., :, None, 6]), torch.sin(boxes[..., :, None, 6])
    inside = (pz - cz).abs() <= boxes[..., :, None, 5] / 2 + eps
    ox, oy = px - cx, py - cy
    inside &= (ox * cos + oy * sin).abs() <= boxes[..., :, None, 3] / 2 + eps
    inside &= (oy * cos - ox * sin).abs() <= boxes[..., :, None, 4] / 2 + eps
    return inside.transpose(-1, -2)


@accepts_numpy
def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, eps: float = 0.0,
                    chunk_elements: int = 1 << 24) -> torch.Tensor:
    """Which points lie in which rotated boxes (faces included).

    ``points`` (..., N, 3+), ``boxes`` (..., M, 7) with the same (or broadcastable) leading
    dimensions, e.g. (N, 3) x (M, 7) or (B, N, 3) x (B, M, 7). Returns a bool tensor (..., N, M).
    ``eps`` (metres) grows every box by that much on each side. The points are processed in
    chunks of about ``chunk_elements`` point-box pairs so that 20k points x 256 proposals x batch 8
    never needs gigabytes.
    """
    _check_points(points)
    _check_boxes(boxes)
    if _one_scene_on_cpu(points, boxes):
        # The common data-pipeline case (one scene, all its points): a compiled loop, ~10x faster.
        from ._cpu_kernels import points_in_boxes_kernel

        return torch.from_numpy(points_in_boxes_kernel(*_kernel_arrays(points, boxes), float(eps)))
    return points_in_boxes_torch(points, boxes, eps, chunk_elements)


def _one_scene_on_cpu(points: torch.Tensor, boxes: torch.Tensor) -> bool:
    """(N, 3+) points and (M, 7) boxes in CPU memory: the case the numba kernels take."""
    return points.device.type == "cpu" and boxes.device.type == "cpu" and points.dim() == 2 and boxes.dim() == 2


def _kernel_arrays(points: torch.Tensor, boxes: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """xyz and boxes as C-contiguous numpy arrays of their promoted dtype (the kernels' input);
    float32 for half-precision inputs (numpy has no bfloat16, the kernels no float16), whose
    values float32 holds exactly."""
    dtype = torch.promote_types(points.dtype, boxes.dtype)
    if dtype not in (torch.float32, torch.float64):
        dtype = torch.float32
    return points[:, :3].detach().to(dtype).contiguous().numpy(), boxes.detach().to(dtype).contiguous().numpy()


def _check_one_scene(function: str, points: torch.Tensor, boxes: torch.Tensor) -> None:
    """The inputs of the one-scene kernels: (N, 3+) points and (M, 7) boxes; ValueError naming ``function``."""
    _check_points(points)
    _check_boxes(boxes)
    if points.dim() != 2 or boxes.dim() != 2:
        raise ValueError(f"{function} takes (N, 3+) points and (M, 7) boxes, got "
                         f"{tuple(points.shape)} and {tuple(boxes.shape)}")


@accepts_numpy
def first_containing_box(points: torch.Tensor, boxes: torch.Tensor,
                         eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3+) points, (M, 7) boxes -> ((N,) bool: in some box, (N,) int64: the first box containing it).

    "First" in the order of ``boxes`` (0 where a point is in none); containment as
    :func:`points_in_boxes`. On CPU a compiled loop that stops at that box (no (N, M) matrix).
    """
    _check_one_scene("first_containing_box", points, boxes)
    if _one_scene_on_cpu(points, boxes):
        from ._cpu_kernels import first_box_kernel

        first = torch.from_numpy(first_box_kernel(*_kernel_arrays(points, boxes), float(eps)))
        return first >= 0, first.clamp_min(0)
    return first_containing_box_torch(points, boxes, eps)


def first_containing_box_torch(points: torch.Tensor, boxes: torch.Tensor,
                               eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The device-agnostic path of :func:`first_containing_box`."""
    inside = points_in_boxes_torch(points, boxes, eps)
    if inside.shape[1] == 0:
        return inside.any(-1), torch.zeros(inside.shape[0], dtype=torch.int64, device=inside.device)
    return inside.max(-1)  # the first maximal index: the first True of each row


@accepts_numpy
def boxes_holding_points(points: torch.Tensor, boxes: torch.Tensor, at_least: int,
                         eps: float = 0.0) -> torch.Tensor:
    """(N, 3+) points, (M, 7) boxes -> (M,) bool: the box contains at least ``at_least`` of the points.

    ``points_in_boxes(points, boxes, eps).sum(0) >= at_least``; on CPU a compiled loop that stops
    counting a box once it is reached (VoteNet's empty-box test needs 5 of 20,000 points).
    """
    _check_one_scene("boxes_holding_points", points, boxes)
    if _one_scene_on_cpu(points, boxes):
        from ._cpu_kernels import boxes_holding_kernel

        return torch.from_numpy(boxes_holding_kernel(*_kernel_arrays(points, boxes), float(eps), int(at_least)))
    return boxes_holding_points_torch(points, boxes, at_least, eps)


def boxes_holding_points_torch(points: torch.Tensor, boxes: torch.Tensor, at_least: int,
                               eps: float = 0.0) -> torch.Tensor:
    """The device-agnostic path of :func:`boxes_holding_points`."""
    return points_in_boxes_torch(points, boxes, eps).sum(0) >= at_least


@accepts_numpy
def first_points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, limit: int,
                          eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Per box the first ``limit`` points it contains, in the order of ``points``, and how many it contains.

    (N, 3+) points, (M, 7) boxes -> (index (M, limit) int64 into the points, -1 past the count;
    count (M,) int64). Containment as :func:`points_in_boxes`; on CPU one compiled pass per box.
    """
    _check_points(points)
    _check_boxes(boxes)
    if points.dim() != 2 or boxes.dim() != 2:
        raise ValueError(f"first_points_in_boxes takes (N, 3+) points and (M, 7) boxes, got "
                         f"{tuple(points.shape)} and {tuple(boxes.shape)}")
    if not is_whole_number(limit, 1):
        raise ValueError(f"first_points_in_boxes: limit must be a positive integer, got {limit!r}")
    limit = int(limit)  # a numpy integer would reach the compiled kernel as another type
    if _one_scene_on_cpu(points, boxes):
        from ._cpu_kernels import first_points_in_boxes_kernel

        index, count = first_points_in_boxes_kernel(*_kernel_arrays(points, boxes), float(eps), limit)
        return torch.from_numpy(index), torch.from_numpy(count)
    return first_points_in_boxes_torch(points, boxes, limit, eps)


def first_points_in_boxes_torch(points: torch.Tensor, boxes: torch.Tensor, limit: int,
                                eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The device-agnostic path of :func:`first_points_in_boxes`."""
    inside = points_in_boxes_torch(points, boxes, eps).T  # (M, N)
    count = inside.sum(-1)
    # Inside points keep their index as the key, the others N: the smallest keys are the first inside points.
    num_points = points.shape[0]
    key = torch.where(inside, torch.arange(num_points, device=points.device), num_points)
    first = key.topk(min(limit, num_points), -1, largest=False, sorted=True).values
    index = torch.full((boxes.shape[0], limit), -1, dtype=torch.int64, device=points.device)
    index[:, :first.shape[1]] = torch.where(first < num_points, first, -1)
    return index, count


def points_in_boxes_torch(points: torch.Tensor, boxes: torch.Tensor, eps: float = 0.0,
                          chunk_elements: int = 1 << 24) -> torch.Tensor:
    """The device-agnostic path of :func:`points_in_boxes` (GPU, batched inputs)."""
    n, m = points.shape[-2], boxes.shape[-2]
    # numpy's broadcast_shapes: torch's imports sympy on first use (~1 s).
    lead = np.broadcast_shapes(tuple(points.shape[:-2]), tuple(boxes.shape[:-2]))
    pairs_per_point = max(1, m * math.prod(lead))
    step = max(1, chunk_elements // pairs_per_point)
    if n <= step:
        return _in_box_chunk(points, boxes, eps)
    return torch.cat([_in_box_chunk(points[..., i:i + step, :], boxes, eps)
                      for i in range(0, n, step)], -2)


@accepts_numpy
def enlarge_boxes(boxes: torch.Tensor, ratio: float = 1.0, margin: float = 0.0) -> torch.Tensor:
    """Grow boxes about their centres: sizes become ``sizes * ratio + 2 * margin``.

    ``ratio`` is relative (1.2 = 20 % larger along every axis); ``margin`` is in metres and added on
    *each* side. LiDAR-RCNN enlarges by a fixed margin; both are offered, and they compose.
    """
    _check_boxes(boxes)
    if ratio <= 0:
        raise ValueError(f"enlarge ratio must be positive, got {ratio}")
    sizes = boxes[..., 3:6] * ratio + 2 * margin
    return torch.cat([boxes[..., 0:3], sizes, boxes[..., 6:7]], -1)


@accepts_numpy
def limit_period(angle: torch.Tensor, offset: float = 0.5, period: float = 2 * math.pi) -> torch.Tensor:
    """Wrap angles into ``[-offset * period, (1 - offset) * period)``."""
    return angle - torch.floor(angle / period + offset) * period


@accepts_numpy
def boxes_to_axis_aligned(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) rotated boxes -> (..., 6) ``[xmin, ymin, zmin, xmax, ymax, zmax]`` of their corners.

    This is the extent VoteNet's and MMDetection3D's SUN RGB-D NMS compares.
    """
    corners = box_corners(boxes)
    return torch.cat([corners.amin(-2), corners.amax(-2)], -1)


@accepts_numpy
def flip_boxes_x(boxes: torch.Tensor) -> torch.Tensor:
    """Mirror boxes in the y-z plane (x -> -x): the heading mirrors too (yaw -> pi - yaw)."""
    _check_boxes(boxes)
    out = boxes.clone()
    out[..., 0] = -boxes[..., 0]
    out[..., 6] = limit_period(math.pi - boxes[..., 6])
    return out


@accepts_numpy
def rotate_boxes_z(boxes: torch.Tensor, angle: torch.Tensor | float) -> torch.Tensor:
    """Rotate boxes counter-clockwise by ``angle`` about the z axis through the origin."""
    _check_boxes(boxes)
    angle = torch.as_tensor(angle, dtype=boxes.dtype, device=boxes.device)
    out = boxes.clone()
    cos, sin = torch.cos(angle), torch.sin(angle)
    out[..., 0] = boxes[..., 0] * cos - boxes[..., 1] * sin
    out[..., 1] = boxes[..., 0] * sin + boxes[..., 1] * cos
    out[..., 6] = limit_period(boxes[..., 6] + angle)
    return out


@accepts_numpy
def scale_boxes(boxes: torch.Tensor, factor: torch.Tensor | float) -> torch.Tensor:
    """Scale boxes (centres and sizes) about the origin by ``factor``."""
    _check_boxes(boxes)
    factor = torch.as_tensor(factor, dtype=boxes.dtype, device=boxes.device)
    return torch.cat([boxes[..., :6] * factor, boxes[..., 6:7]], -1)

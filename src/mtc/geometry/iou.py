"""Exact IoU of boxes: yaw-rotated 3D boxes and axis-aligned extents.

Rotated boxes follow the project convention of :mod:`mtc.geometry.boxes` (``[x, y, z, dx, dy,
dz, yaw]``, full sizes, rotation about +z only). Because the boxes are upright, their
intersection is a prism: the bird's-eye-view (BEV) intersection polygon of the two rotated
rectangles times the overlap of the vertical extents. So

    IoU = area(BEV_a ∩ BEV_b) * overlap_z / (vol_a + vol_b - area(BEV_a ∩ BEV_b) * overlap_z),

the definition of VoteNet's ``box3d_iou`` (polygon clipping + scipy convex hull) and of
MMDetection3D's ``DepthInstance3DBoxes.overlaps`` (``box_iou_rotated`` x height overlap).

The BEV intersection of two convex quadrilaterals is computed exactly, vectorised over pairs,
in the frame of the first box (where it is axis-aligned): the intersection polygon's vertices
are the corners of either rectangle that lie inside the other plus the crossings of their edges
(at most 4 + 4 + 16 candidates); the valid candidates are ordered by angle about their centroid
and the area follows from the shoelace formula. Inside tests and crossings use a tolerance of
some hundreds of ulps of the larger box size, so that touching/shared edges and identical boxes
(where every candidate lies on a boundary) are counted; the error this can introduce is bounded
by tolerance x perimeter (~1e-12 relative in float64; measured against shapely: <= 3e-11
absolute on 20,000 near-degenerate pairs, where shapely itself fails on some touching pairs).
In float32 the answer is good to ~1e-4 for thin boxes (rounding of the corners), ~1e-6 usually.
Unlike VoteNet's ``polygon_clip``, collinear edges (boxes shifted along their heading) are safe:
VoteNet's exact ``>= 0`` inside test can send a vertex lying on a clip line "outside" and then
intersect two parallel lines.

Degenerate pairs give finite answers: a zero-size box has IoU 0 with everything (including
itself: ``0 / 0`` is defined as 0 here), never NaN.

All functions are plain torch (CPU or GPU, no loop over pairs) and also accept numpy arrays.
Pairs whose BEV circumcircles or vertical extents are apart are answered 0 without clipping;
large problems are processed in chunks of ``chunk_pairs`` pairs.
"""

from __future__ import annotations

import numpy as np
import torch

from ..checks import whole_number
from .boxes import BOX_DIM, accepts_numpy, box_corners

__all__ = ["box3d_iou", "box3d_iou_aligned", "box3d_iou_upper_bound", "bev_intersection_area", "axis_aligned_iou",
           "axis_aligned_iou_aligned", "DEFAULT_CHUNK_PAIRS"]

# Pairs per chunk on CPU: 24 candidate vertices x ~8 live (24, P) temporaries x 8 bytes => ~6 MB
# at 4096 pairs, about what stays in cache; measured fastest of 2k..128k on a 2-core Xeon (1.7x
# faster than 64k). A GPU wants large chunks (fewer kernel launches).
DEFAULT_CHUNK_PAIRS = 1 << 12
_GPU_CHUNK_PAIRS = 1 << 20

# Relative tolerance of inside tests and edge-crossing parameters, in units of the larger box
# size: some hundreds of ulps (float64 2.2e-16, float32 1.2e-7), well above the rounding of
# the corners (a few ulps) so that shared boundaries are caught, and small enough that the
# area error it can cause (tolerance x edge length) stays ~1e-12 relative even for thin boxes.
_REL_TOL = {torch.float64: 1e-13, torch.float32: 4e-6}
# Edges of b whose component along one of a's axes is below this (relative) are treated as
# parallel to it.
_PARALLEL_TOL = {torch.float64: 1e-14, torch.float32: 1e-6}


def _resolve_dtype(dtype, *tensors: torch.Tensor) -> torch.dtype:
    """The floating dtype to compute in: ``dtype`` if given, else the inputs' promoted dtype
    (half precision is widened to float32: its 3 significant digits cannot clip polygons)."""
    if dtype is not None:
        if not isinstance(dtype, torch.dtype):
            dtype = torch.from_numpy(np.empty(0, dtype=np.dtype(dtype))).dtype
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"IoU dtype must be float32 or float64, got {dtype}")
        return dtype
    promoted = tensors[0].dtype
    for tensor in tensors[1:]:
        promoted = torch.promote_types(promoted, tensor.dtype)
    return torch.float64 if promoted == torch.float64 else torch.float32


def _validate_rotated(boxes: torch.Tensor, name: str, pairwise: bool = True) -> None:
    if not isinstance(boxes, torch.Tensor):
        raise ValueError(f"{name} must be a torch tensor or numpy array, got {type(boxes).__name__}")
    min_ndim, shape = (2, f"(..., N, {BOX_DIM})") if pairwise else (1, f"(..., {BOX_DIM})")
    if boxes.ndim < min_ndim or boxes.shape[-1] != BOX_DIM:
        raise ValueError(f"{name} must have shape {shape} ([x, y, z, dx, dy, dz, yaw]); "
                         f"got {tuple(boxes.shape)}")
    if boxes.numel() == 0:
        return
    if not bool(torch.isfinite(boxes).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    if bool((boxes[..., 3:6] < 0).any()):
        raise ValueError(f"{name} has negative sizes (dx, dy, dz must be >= 0)")


def _validate_axis_aligned(boxes: torch.Tensor, name: str) -> None:
    if not isinstance(boxes, torch.Tensor):
        raise ValueError(f"{name} must be a torch tensor or numpy array, got {type(boxes).__name__}")
    if boxes.ndim < 1 or boxes.shape[-1] != 6:
        raise ValueError(f"{name} must have shape (..., 6) ([xmin, ymin, zmin, xmax, ymax, zmax]); "
                         f"got {tuple(boxes.shape)}")
    if boxes.numel() == 0:
        return
    if not bool(torch.isfinite(boxes).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    if bool((boxes[..., 3:] < boxes[..., :3]).any()):
        raise ValueError(f"{name} has max < min on some axis")


def _pseudo_angle(dx: torch.Tensor, dy: torch.Tensor) -> torch.Tensor:
    """A cheap non-decreasing function of ``atan2(dy, dx)`` with values in [-2, 2] (the two ends
    meet at the -x axis, which is harmless for a cyclic order)."""
    tiny = torch.finfo(dx.dtype).tiny
    return torch.copysign(1 - dx / (dx.abs() + dy.abs() + tiny), dy)


def _argsort_rows(keys: torch.Tensor) -> torch.Tensor:
    """argsort along dim 1 of a (P, k) tensor with short rows. On CPU numpy's sort is used: for
    rows of 24 it is ~4x faster than torch's (measured, torch 2.x); the order of equal keys
    does not matter to the callers."""
    if keys.device.type == "cpu":
        return torch.from_numpy(np.argsort(keys.detach().numpy(), axis=1))
    return keys.argsort(1)


# Per-box quantities, packed as the rows of one (25, N) tensor: a chunk of pairs gathers each
# side with one index_select along dim 1, and every quantity is then a contiguous (P,) row --
# on CPU, element-wise ops on strided columns cost several times more than on contiguous rows.
# Rows: centre (0:3), half sizes (3:6), then the ones below.
_COS, _SIN, _VOLUME = 6, 7, 8
_OWN_X, _OWN_Y = slice(9, 13), slice(13, 17)        # 4 bottom corners in the box's own frame
_WORLD_X, _WORLD_Y = slice(17, 21), slice(21, 25)   # the same, about the centre, world axes


def _prepare(boxes: torch.Tensor) -> torch.Tensor:
    """(N, 7) boxes -> (25, N) packed per-box quantities (see the row indices above)."""
    sizes, yaw = boxes[:, 3:6], boxes[:, 6:7]
    zeros = torch.zeros_like(boxes[:, :3])
    # box_corners' bottom face: CCW from above, the project's documented corner order.
    own = box_corners(torch.cat([zeros, sizes, torch.zeros_like(yaw)], 1))[:, :4, :2]
    own_x, own_y = own[..., 0].T, own[..., 1].T                          # (4, N)
    cos, sin = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    return torch.cat([boxes[:, 0:3].T, sizes.T / 2, cos[None], sin[None], sizes.prod(1)[None],
                      own_x, own_y, own_x * cos - own_y * sin, own_x * sin + own_y * cos], 0)


def _pair_bev_area(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """BEV intersection area of P rectangle pairs given their packed rows (25, P) -> (P,).

    The computation runs in box a's frame (a's centre at the origin, its heading along +x), where
    a is the axis-aligned rectangle ``|x| <= dx_a/2, |y| <= dy_a/2``: coordinates stay small, and
    the crossings of b's edges with a's edges become divisions by a single component.
    Arrays are (k, P): candidate vertex k of pair p.
    """
    dtype = a.dtype
    half_ax, half_ay = a[3:4], a[4:5]                                    # (1, P)
    half_bx, half_by = b[3:4], b[4:5]
    cos_a, sin_a = a[_COS:_COS + 1], a[_SIN:_SIN + 1]
    cos_b, sin_b = b[_COS:_COS + 1], b[_SIN:_SIN + 1]
    rel_x, rel_y = b[0:1] - a[0:1], b[1:2] - a[1:2]
    # b's centre and corners rotated into a's frame (rotation by -yaw_a).
    centre_bx = rel_x * cos_a + rel_y * sin_a
    centre_by = rel_y * cos_a - rel_x * sin_a
    world_bx, world_by = b[_WORLD_X], b[_WORLD_Y]                          # (4, P)
    bx = centre_bx + world_bx * cos_a + world_by * sin_a
    by = centre_by + world_by * cos_a - world_bx * sin_a
    ax, ay = a[_OWN_X], a[_OWN_Y]

    scale = torch.maximum(torch.maximum(half_ax, half_ay), torch.maximum(half_bx, half_by)) * 2
    tol = _REL_TOL[dtype] * scale

    # a's corners inside b: tested in b's frame against b's parameters, not its rounded corners.
    cos_r = cos_b * cos_a + sin_b * sin_a    # relative yaw, yaw_b - yaw_a
    sin_r = sin_b * cos_a - cos_b * sin_a
    ox, oy = ax - centre_bx, ay - centre_by
    a_in_b = (((ox * cos_r + oy * sin_r).abs() <= half_bx + tol)
              & ((oy * cos_r - ox * sin_r).abs() <= half_by + tol))
    b_in_a = (bx.abs() <= half_ax + tol) & (by.abs() <= half_ay + tol)

    # Crossings of b's edges (q + w s, w in [0, 1]) with the lines x = +-dx_a/2 and y = +-dy_a/2,
    # kept where the crossing lies on a's edge. An edge (nearly) parallel to a line never
    # crosses it properly -- a collinear overlap is covered by the corner tests, and skipping a
    # crossing at an angle below _PARALLEL_TOL moves the polygon by less than that times the
    # edge length; the guard also keeps w finite, so masks can be applied by multiplication.
    sx, sy = bx.roll(-1, 0) - bx, by.roll(-1, 0) - by
    parallel_tol = _PARALLEL_TOL[dtype] * scale
    xs, ys, oks = [], [], []
    for line, (q_along, q_across, s_along, s_across, half_line, half_edge) in (
            ("x", (bx, by, sx, sy, half_ax, half_ay)), ("y", (by, bx, sy, sx, half_ay, half_ax))):
        moving = s_along.abs() > parallel_tol
        safe = s_along + (~moving).to(dtype)
        for sign in (1.0, -1.0):
            along = sign * half_line
            w = (along - q_along) / safe
            across = q_across + w * s_across
            ok = moving & (w >= -_REL_TOL[dtype]) & (w <= 1 + _REL_TOL[dtype]) & (across.abs() <= half_edge + tol)
            xs.append(along.expand_as(across) if line == "x" else across)
            ys.append(across if line == "x" else along.expand_as(across))
            oks.append(ok)

    valid = torch.cat([a_in_b, b_in_a] + oks, 0).to(dtype)                         # (24, P)
    px = torch.cat([ax, bx] + xs, 0) * valid
    py = torch.cat([ay, by] + ys, 0) * valid
    count = valid.sum(0, keepdim=True)
    # Centre on the centroid of the valid vertices; invalid ones then sit at the origin, where
    # they add nothing to the shoelace sum below.
    px = (px - px.sum(0, keepdim=True) / count.clamp(min=1)) * valid
    py = (py - py.sum(0, keepdim=True) / count.clamp(min=1)) * valid
    # Sorting runs along contiguous rows: (P, 24) from here on.
    angle = (_pseudo_angle(px, py) + (1 - valid) * 10).T  # invalid ones sort last
    order = _argsort_rows(angle)
    px, py = px.T.contiguous().gather(1, order), py.T.contiguous().gather(1, order)
    # Shoelace over the chain of valid vertices (terms into the zeroed tail vanish) plus the
    # closing edge from the last valid vertex back to the first.
    chain = (px[:, :-1] * py[:, 1:] - py[:, :-1] * px[:, 1:]).sum(1)
    last = (count.long() - 1).clamp(min=0).T
    closing = px.gather(1, last)[:, 0] * py[:, 0] - py.gather(1, last)[:, 0] * px[:, 0]
    return ((chain + closing) / 2).clamp(min=0)


def _iou_from_prepared(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Packed rows (25, P) x (25, P) -> (P,) 3D IoU."""
    bev = _pair_bev_area(a, b)
    top = torch.minimum(a[2] + a[5], b[2] + b[5])
    bottom = torch.maximum(a[2] - a[5], b[2] - b[5])
    intersection = bev * (top - bottom).clamp(min=0)
    union = a[_VOLUME] + b[_VOLUME] - intersection
    # Zero-volume pairs (union 0) have IoU 0 by definition, not 0/0.
    iou = intersection / torch.where(union > 0, union, torch.ones_like(union))
    return torch.where(union > 0, iou, torch.zeros_like(iou)).clamp(0, 1)


def _may_overlap(kind: str, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cheap conservative test on raw box pairs given as rows (7, P) x (7, P): False only where
    the kernel's answer is surely 0 -- BEV circumcircles apart or a zero-area rectangle, and for
    the IoU also vertical extents apart or a zero volume."""
    dx, dy = a[0] - b[0], a[1] - b[1]
    reach = (torch.hypot(a[3], a[4]) + torch.hypot(b[3], b[4])) * (0.5 * (1 + 1e-6))  # margin: rounding
    candidate = (dx * dx + dy * dy <= reach * reach) & (a[3] * a[4] > 0) & (b[3] * b[4] > 0)
    if kind == "iou":
        top = torch.minimum(a[2] + a[5] / 2, b[2] + b[5] / 2)
        bottom = torch.maximum(a[2] - a[5] / 2, b[2] - b[5] / 2)
        candidate &= (top > bottom) & (a[5] > 0) & (b[5] > 0)
    return candidate


_KERNELS = {"iou": _iou_from_prepared, "bev": _pair_bev_area}


def _chunk_size(chunk_pairs: int | None, device: torch.device) -> int:
    if chunk_pairs is None:
        return DEFAULT_CHUNK_PAIRS if device.type == "cpu" else _GPU_CHUNK_PAIRS
    return whole_number(chunk_pairs, "chunk_pairs", 1)


def _pairwise(kind: str, a: torch.Tensor, b: torch.Tensor, chunk_pairs: int | None) -> torch.Tensor:
    """Evaluate a kernel on every (a_i, b_j) pair: (..., N, 7) x (..., M, 7) -> (..., N, M).

    Per-box quantities are prepared once per box; a chunk of pairs first runs the cheap overlap
    test, and only its candidates are gathered and clipped.
    """
    lead = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    n, m = a.shape[-2], b.shape[-2]
    chunk = _chunk_size(chunk_pairs, a.device)
    flat_a = a.expand(*lead, n, BOX_DIM).reshape(-1, BOX_DIM)
    flat_b = b.expand(*lead, m, BOX_DIM).reshape(-1, BOX_DIM)
    rows_a, rows_b = flat_a.T.contiguous(), flat_b.T.contiguous()
    packed_a, packed_b = _prepare(flat_a), _prepare(flat_b)
    total = flat_a.shape[0] * m
    out = torch.zeros(total, dtype=a.dtype, device=a.device)
    for start in range(0, total, chunk):
        pair = torch.arange(start, min(start + chunk, total), device=a.device)
        row = pair // m                        # = batch * n + i
        index_b = (row // n) * m + pair % m    # = batch * m + j
        candidate = _may_overlap(kind, rows_a[:, row], rows_b[:, index_b]).nonzero().squeeze(1)
        if candidate.numel():
            out[start + candidate] = _KERNELS[kind](packed_a[:, row[candidate]], packed_b[:, index_b[candidate]])
    return out.reshape(*lead, n, m)


def _aligned(kind: str, a: torch.Tensor, b: torch.Tensor, chunk_pairs: int | None) -> torch.Tensor:
    """Evaluate a kernel on paired boxes: (..., 7) x (..., 7) (broadcasting) -> (...)."""
    lead = torch.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    a = a.expand(*lead, BOX_DIM).reshape(-1, BOX_DIM)
    b = b.expand(*lead, BOX_DIM).reshape(-1, BOX_DIM)
    chunk = _chunk_size(chunk_pairs, a.device)
    out = torch.zeros(a.shape[0], dtype=a.dtype, device=a.device)
    candidates = _may_overlap(kind, a.T.contiguous(), b.T.contiguous()).nonzero().squeeze(1)
    for start in range(0, candidates.numel(), chunk):
        index = candidates[start:start + chunk]
        out[index] = _KERNELS[kind](_prepare(a[index]), _prepare(b[index]))
    return out.reshape(lead)


@accepts_numpy
def box3d_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *, dtype=None,
              chunk_pairs: int | None = None, validate: bool = True) -> torch.Tensor:
    """Pairwise exact 3D IoU of yaw-rotated boxes.

    ``boxes_a`` (..., N, 7) and ``boxes_b`` (..., M, 7) in the project box convention; leading
    dimensions broadcast. Returns (..., N, M) with entry [.., i, j] = IoU(a_i, b_j) in [0, 1].
    ``dtype`` (torch.float32 / torch.float64, or a numpy dtype) is the precision of the
    computation and of the answer; by default the inputs' (float64 stays float64, anything else
    becomes float32). ``validate`` checks shapes, finiteness and non-negative sizes (a device
    sync on GPU; pass False in a hot loop whose inputs are known good). ``chunk_pairs`` bounds
    the pairs processed at once (default 4096 on CPU, 2**20 on GPU); pairs whose BEV
    circumcircles or vertical extents are apart skip the polygon clipping (their IoU is 0).
    """
    if validate:
        _validate_rotated(boxes_a, "boxes_a")
        _validate_rotated(boxes_b, "boxes_b")
    compute = _resolve_dtype(dtype, boxes_a, boxes_b)
    return _pairwise("iou", boxes_a.to(compute), boxes_b.to(compute), chunk_pairs)


@accepts_numpy
def box3d_iou_aligned(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *, dtype=None,
                      chunk_pairs: int | None = None, validate: bool = True) -> torch.Tensor:
    """Exact 3D IoU of paired rotated boxes: (..., 7) x (..., 7) (broadcasting) -> (...).

    Same definition, dtype and validation rules as :func:`box3d_iou`; used for IoU targets
    of proposals against their matched ground truth.
    """
    if validate:
        _validate_rotated(boxes_a, "boxes_a", pairwise=False)
        _validate_rotated(boxes_b, "boxes_b", pairwise=False)
    compute = _resolve_dtype(dtype, boxes_a, boxes_b)
    return _aligned("iou", boxes_a.to(compute), boxes_b.to(compute), chunk_pairs)


@accepts_numpy
def box3d_iou_upper_bound(boxes_a: torch.Tensor, boxes_b: torch.Tensor) -> torch.Tensor:
    """A cheap upper bound of :func:`box3d_iou_aligned`: (..., 7) x (..., 7) -> (...) float64.

    The intersection of two boxes lies inside the intersection of their axis-aligned extents
    (those of :func:`~mtc.geometry.boxes_to_axis_aligned`), and IoU = I / (V_a + V_b - I) grows
    with the intersection volume I, so the extents' intersection gives a bound (inflated by a
    relative 1e-9 against rounding; always float64, so that it is not rounded below the exact
    value). The extents use the closed form ``|cos| dx/2 + |sin| dy/2`` of the corners' extent
    rather than building the 8 corners of every box of every pair. Pairs whose bound is below
    an IoU threshold can skip the exact computation; the evaluation uses that.
    """
    _validate_rotated(boxes_a, "boxes_a", pairwise=False)
    _validate_rotated(boxes_b, "boxes_b", pairwise=False)
    lead = torch.broadcast_shapes(boxes_a.shape[:-1], boxes_b.shape[:-1])
    # Rows (7, P): contiguous per quantity (see _prepare).
    a = boxes_a.to(torch.float64).expand(*lead, BOX_DIM).reshape(-1, BOX_DIM).T.contiguous()
    b = boxes_b.to(torch.float64).expand(*lead, BOX_DIM).reshape(-1, BOX_DIM).T.contiguous()

    def half_extents(boxes):
        # Half extents of the rotated rectangle's corners along x and y (boxes_to_axis_aligned's).
        cos, sin = torch.cos(boxes[6]).abs(), torch.sin(boxes[6]).abs()
        half_x, half_y = boxes[3] / 2, boxes[4] / 2
        return cos * half_x + sin * half_y, sin * half_x + cos * half_y, boxes[5] / 2

    intersection = torch.ones_like(a[0])
    for axis, (extent_a, extent_b) in enumerate(zip(half_extents(a), half_extents(b))):
        # Overlap of [c_a - e_a, c_a + e_a] and [c_b - e_b, c_b + e_b], inflated against rounding.
        overlap = torch.minimum(extent_a + extent_b - (a[axis] - b[axis]).abs(),
                                2 * torch.minimum(extent_a, extent_b))
        intersection = intersection * (overlap * (1 + 1e-9)).clamp(min=0)
    volume_a, volume_b = a[3] * a[4] * a[5], b[3] * b[4] * b[5]
    intersection = torch.minimum(intersection, torch.minimum(volume_a, volume_b))
    union = volume_a + volume_b - intersection
    bound = intersection / torch.where(union > 0, union, torch.ones_like(union))
    bound = torch.where(union > 0, bound, torch.zeros_like(bound)).clamp(0, 1)
    return bound.reshape(lead)


@accepts_numpy
def bev_intersection_area(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *, dtype=None,
                          chunk_pairs: int | None = None, validate: bool = True) -> torch.Tensor:
    """Pairwise area (m^2) of the bird's-eye-view intersection of rotated boxes: (..., N, M).

    Only x, y, dx, dy and yaw are used; shapes and options as :func:`box3d_iou`.
    """
    if validate:
        _validate_rotated(boxes_a, "boxes_a")
        _validate_rotated(boxes_b, "boxes_b")
    compute = _resolve_dtype(dtype, boxes_a, boxes_b)
    return _pairwise("bev", boxes_a.to(compute), boxes_b.to(compute), chunk_pairs)


def _axis_aligned_core(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    # a, b broadcast (..., 6). VoteNet's nms_3d_faster(_samecls) formula: no "+1" on extents
    # (metric coordinates, not pixels), intersection clamped at 0, IoU = inter / union.
    extent = (torch.minimum(a[..., 3:], b[..., 3:]) - torch.maximum(a[..., :3], b[..., :3])).clamp(min=0)
    intersection = extent.prod(-1)
    volume_a = (a[..., 3:] - a[..., :3]).prod(-1)
    volume_b = (b[..., 3:] - b[..., :3]).prod(-1)
    union = volume_a + volume_b - intersection
    iou = intersection / torch.where(union > 0, union, torch.ones_like(union))
    return torch.where(union > 0, iou, torch.zeros_like(iou))


@accepts_numpy
def axis_aligned_iou(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *, dtype=None,
                     validate: bool = True) -> torch.Tensor:
    """Pairwise IoU of axis-aligned boxes ``[xmin, ymin, zmin, xmax, ymax, zmax]``.

    (..., N, 6) x (..., M, 6) -> (..., N, M). Extents have no "+1" (metric coordinates), and a
    pair whose union is empty (two zero-volume boxes) has IoU 0. This is the overlap VoteNet's
    and MMDetection3D's SUN RGB-D NMS uses on :func:`~mtc.geometry.boxes_to_axis_aligned` extents.
    """
    if validate:
        _validate_axis_aligned(boxes_a, "boxes_a")
        _validate_axis_aligned(boxes_b, "boxes_b")
        if boxes_a.ndim < 2 or boxes_b.ndim < 2:
            raise ValueError("axis_aligned_iou takes (..., N, 6) and (..., M, 6); "
                             "use axis_aligned_iou_aligned for paired boxes")
    compute = _resolve_dtype(dtype, boxes_a, boxes_b)
    return _axis_aligned_core(boxes_a.to(compute)[..., :, None, :], boxes_b.to(compute)[..., None, :, :])


@accepts_numpy
def axis_aligned_iou_aligned(boxes_a: torch.Tensor, boxes_b: torch.Tensor, *, dtype=None,
                             validate: bool = True) -> torch.Tensor:
    """IoU of paired axis-aligned boxes: (..., 6) x (..., 6) (broadcasting) -> (...)."""
    if validate:
        _validate_axis_aligned(boxes_a, "boxes_a")
        _validate_axis_aligned(boxes_b, "boxes_b")
    compute = _resolve_dtype(dtype, boxes_a, boxes_b)
    return _axis_aligned_core(boxes_a.to(compute), boxes_b.to(compute))

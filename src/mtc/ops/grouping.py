"""Ball query, and gathering / grouping of channels-last features by index.

Shapes: coordinates ``(B, N, 3)``, features ``(B, N, C)``; see :mod:`mtc.ops.sampling` for
the layout and the ``backend`` argument.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from mtc.geometry import accepts_numpy

from . import _cpu_kernels
from .sampling import (
    Backend,
    as_kernel_array,
    check_coordinates,
    check_count,
    check_same_batch,
    chunk_ranges,
    compute_dtype,
    resolve_backend,
    run_tasks,
    tasks_per_cloud,
)

# Elements of one (B, S_chunk, N) distance block on the torch path: 2^23 keeps the peak of one
# chunk (a few float and int64 blocks) near 300 MB, e.g. B=8, N=20k -> 52 centres per chunk.
_TORCH_CHUNK_ELEMENTS = 1 << 23
# Relative margin of the CPU grid cell over the radius (see _cpu_kernels: exactness rule).
_GRID_MARGIN = 1e-5
# The CPU grid has at most this many cells per point (the cell grows for tiny radii).
_GRID_CELLS_PER_POINT = 8


@accepts_numpy
def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, k: int,
               backend: Backend = "auto") -> torch.Tensor:
    """Up to ``k`` neighbours of every centre within ``radius``: (B, S, k) int64 indices into xyz.

    Semantics of the reference CUDA kernel (VoteNet ``pointnet2`` / MMCV ``ball_query`` with
    ``min_radius = 0``): the first ``k`` indices *in index order* (not the nearest) whose squared
    distance to the centre is strictly below ``radius**2``, that square taken in the input dtype;
    if fewer than ``k`` qualify, the rest of the row repeats the first hit; if none does, the row
    is all 0 (the reference's zero-initialised output) -- callers that care must test for that,
    e.g. by checking the distance of point 0.

    xyz (B, N, 3) with N >= 1, centers (B, S, 3), radius > 0, k >= 1. Not differentiable.
    """
    op = "ball_query"
    check_coordinates(xyz, "xyz", op)
    check_coordinates(centers, "centers", op)
    check_same_batch(op, xyz=xyz, centers=centers)
    k = check_count(k, "k", op, 1)
    if not isinstance(radius, (int, float, np.floating, np.integer)) or isinstance(radius, bool) \
            or not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"{op}: radius must be a finite number > 0, got {radius!r}")
    if xyz.shape[1] == 0:
        raise ValueError(f"{op}: xyz has no points (shape {tuple(xyz.shape)})")
    dtype = compute_dtype(xyz, centers)
    # The reference squares the radius in the kernel's dtype; so do both paths.
    numpy_dtype = np.float32 if dtype == torch.float32 else np.float64
    radius2 = numpy_dtype(numpy_dtype(radius) * numpy_dtype(radius))
    batch, n_centres = centers.shape[0], centers.shape[1]
    if batch == 0 or n_centres == 0:
        return torch.zeros((batch, n_centres, k), dtype=torch.int64, device=xyz.device)
    if resolve_backend(backend, xyz.device, op) == "numba":
        return torch.from_numpy(_ball_query_numba(as_kernel_array(xyz, dtype), as_kernel_array(centers, dtype),
                                                  float(radius), radius2, k))
    with torch.no_grad():
        return _ball_query_torch(xyz.to(dtype), centers.to(dtype), float(radius2), k)


def _ball_query_numba(points: np.ndarray, centres: np.ndarray, radius: float, radius2, k: int) -> np.ndarray:
    """One grid per cloud, then chunks of centres, all on the thread pool."""
    batch = points.shape[0]
    cell = radius * (1.0 + _GRID_MARGIN)
    max_cells = max(_GRID_CELLS_PER_POINT * points.shape[1], 4096)
    grids: list = [None] * batch

    def build(b: int) -> None:
        grids[b] = _cpu_kernels.build_grid(points[b], cell, max_cells)

    run_tasks([functools.partial(build, b) for b in range(batch)])
    out = np.zeros((batch, centres.shape[1], k), dtype=np.int64)
    run_tasks([functools.partial(_cpu_kernels.ball_query_centres, points[b], *grids[b], centres[b, start:stop],
                                 radius2, out[b, start:stop])
               for b in range(batch) for start, stop in chunk_ranges(centres.shape[1], tasks_per_cloud(batch))])
    return out


def _ball_query_torch(xyz: torch.Tensor, centers: torch.Tensor, radius2: float, k: int) -> torch.Tensor:
    """Chunks of centres against all points: mask, then the k smallest hit indices by top-k."""
    batch, n_points, _ = xyz.shape
    n_centres = centers.shape[1]
    x, y, z = (c[:, None, :] for c in xyz.permute(2, 0, 1).contiguous())  # (B, 1, N) each
    index = torch.arange(n_points, device=xyz.device)
    found = min(k, n_points)
    out = torch.empty((batch, n_centres, k), dtype=torch.int64, device=xyz.device)
    chunk = max(1, _TORCH_CHUNK_ELEMENTS // max(1, batch * n_points))
    for start in range(0, n_centres, chunk):
        centre = centers[:, start:start + chunk]  # (B, Sc, 3)
        dx = centre[..., 0:1] - x
        dy = centre[..., 1:2] - y
        dz = centre[..., 2:3] - z
        inside = dx * dx + dy * dy + dz * dz < radius2  # radius2 is exact in the dtype
        # Misses get key N, larger than any index, so the k smallest keys are the first k hits.
        keys = torch.where(inside, index, n_points)
        first = keys.topk(found, dim=-1, largest=False, sorted=True).values  # (B, Sc, found)
        first_hit = first[..., :1]
        rows = torch.where(first < n_points, first, first_hit)
        rows = torch.where(first_hit < n_points, rows, 0)  # no hit at all: zeros, as the reference
        out[:, start:start + chunk, :found] = rows
        out[:, start:start + chunk, found:] = rows[..., :1]
    return out


def check_index(idx, name: str, op: str, ndim: int, shape_text: str, n_points: int) -> torch.Tensor:
    if not isinstance(idx, torch.Tensor):
        raise ValueError(f"{op}: {name} must be a torch tensor or numpy array, got {type(idx).__name__}")
    if idx.ndim != ndim:
        raise ValueError(f"{op}: {name} must have shape {shape_text}, got {tuple(idx.shape)}")
    if idx.is_floating_point() or idx.is_complex() or idx.dtype == torch.bool:
        raise ValueError(f"{op}: {name} must hold integer indices, got {idx.dtype}")
    if idx.numel() > 0:
        low, high = int(idx.min()), int(idx.max())
        if low < 0 or high >= n_points:
            raise ValueError(f"{op}: {name} holds indices in [{low}, {high}] but there are only "
                             f"{n_points} points (valid: 0 .. {n_points - 1})")
    return idx.long()


def check_features(features, op: str) -> torch.Tensor:
    if not isinstance(features, torch.Tensor):
        raise ValueError(f"{op}: features must be a torch tensor or numpy array, got {type(features).__name__}")
    if features.ndim != 3:
        raise ValueError(f"{op}: features must have shape (B, N, C) (channels last), got {tuple(features.shape)}")
    return features


@accepts_numpy
def gather_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (B, N, C), idx (B, S) -> (B, S, C) with ``out[b, s] = features[b, idx[b, s]]``.

    Plain differentiable torch indexing: gradients flow to ``features`` (summed over repeats).
    Indices are range-checked (one min/max reduction) so a bad index is a ValueError, not a
    device-side assert.
    """
    op = "gather_points"
    features = check_features(features, op)
    idx = check_index(idx, "idx", op, 2, "(B, S)", features.shape[1])
    check_same_batch(op, features=features, idx=idx)
    return features.gather(1, idx[..., None].expand(-1, -1, features.shape[2]))


@accepts_numpy
def group_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (B, N, C), idx (B, S, k) -> (B, S, k, C): the features of every centre's neighbours.

    Typically ``idx`` comes from :func:`ball_query`. Differentiable in ``features``.
    """
    op = "group_points"
    features = check_features(features, op)
    idx = check_index(idx, "idx", op, 3, "(B, S, k)", features.shape[1])
    check_same_batch(op, features=features, idx=idx)
    batch, n_centres, k = idx.shape
    flat = idx.reshape(batch, n_centres * k, 1).expand(-1, -1, features.shape[2])
    return features.gather(1, flat).reshape(batch, n_centres, k, features.shape[2])

"""Three-nearest-neighbour search and interpolation: PointNet++ feature propagation.

Shapes: coordinates ``(B, n, 3)`` / ``(B, m, 3)``, features ``(B, m, C)`` channels last; see
:mod:`mtc.ops.sampling` for the layout and the ``backend`` argument.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from mtc.geometry import accepts_numpy

from . import _cpu_kernels
from .grouping import check_features, check_index, gather_points
from .sampling import (
    Backend,
    as_kernel_array,
    check_coordinates,
    check_same_batch,
    chunk_ranges,
    compute_dtype,
    resolve_backend,
    run_tasks,
    tasks_per_cloud,
)

# Elements of one (B, n_chunk, m) distance block on the torch path (see grouping).
_TORCH_CHUNK_ELEMENTS = 1 << 23
# PointNet++ feature propagation: weights 1 / (d + eps), normalised.
INVERSE_DISTANCE_EPS = 1e-8


@accepts_numpy
def three_nn(unknown: torch.Tensor, known: torch.Tensor,
             backend: Backend = "auto") -> tuple[torch.Tensor, torch.Tensor]:
    """The 3 nearest known points of every unknown point.

    unknown (B, n, 3), known (B, m, 3) -> ``(dist, idx)``, both (B, n, 3): ``dist`` the
    Euclidean distances (the reference kernel computes squared distances; its Python wrapper, in
    VoteNet and MMCV alike, returns their square root -- so does this), ascending; ``idx`` int64.
    Equal distances keep the lower index first (the reference's strict-``<`` insertion). With
    m < 3 the missing slots hold index 0 and distance +inf, as the reference's do, which gives
    them zero weight in :func:`interpolate_features`.

    Not differentiable: the result is computed without autograd, as the reference's is.
    """
    op = "three_nn"
    check_coordinates(unknown, "unknown", op)
    check_coordinates(known, "known", op)
    check_same_batch(op, unknown=unknown, known=known)
    if known.shape[1] == 0:
        raise ValueError(f"{op}: known has no points (shape {tuple(known.shape)})")
    dtype = compute_dtype(unknown, known)
    batch, n_unknown = unknown.shape[0], unknown.shape[1]
    if batch == 0 or n_unknown == 0:
        empty = torch.zeros((batch, n_unknown, 3), dtype=dtype, device=unknown.device)
        return empty, empty.long()
    if resolve_backend(backend, unknown.device, op) == "numba":
        points, reference = as_kernel_array(unknown, dtype), as_kernel_array(known, dtype)
        dist2 = np.empty((batch, n_unknown, 3), dtype=points.dtype)
        idx = np.empty((batch, n_unknown, 3), dtype=np.int64)
        run_tasks([functools.partial(_cpu_kernels.three_nn_points, points[b, start:stop], reference[b],
                                     dist2[b, start:stop], idx[b, start:stop])
                   for b in range(batch) for start, stop in chunk_ranges(n_unknown, tasks_per_cloud(batch))])
        return torch.from_numpy(dist2).sqrt(), torch.from_numpy(idx)
    with torch.no_grad():
        dist2, idx = _three_nn_torch(unknown.to(dtype), known.to(dtype))
    return dist2.sqrt(), idx


def _three_nn_torch(unknown: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Chunks of unknown points against all known: three rounds of first-minimum, then mask it.

    ``argmin`` returns the first minimum, which reproduces the reference's tie order exactly
    (``topk`` does not promise an order among equal values; ``cdist`` rounds differently).
    """
    batch, n_unknown, _ = unknown.shape
    n_known = known.shape[1]
    x, y, z = (c[:, None, :] for c in known.permute(2, 0, 1).contiguous())  # (B, 1, m) each
    dist2 = torch.empty((batch, n_unknown, 3), dtype=unknown.dtype, device=unknown.device)
    idx = torch.empty((batch, n_unknown, 3), dtype=torch.int64, device=unknown.device)
    chunk = max(1, _TORCH_CHUNK_ELEMENTS // max(1, batch * n_known))
    for start in range(0, n_unknown, chunk):
        point = unknown[:, start:start + chunk]  # (B, nc, 3)
        dx = point[..., 0:1] - x
        dy = point[..., 1:2] - y
        dz = point[..., 2:3] - z
        d = dx * dx + dy * dy + dz * dz  # (B, nc, m)
        for slot in range(3):
            nearest = d.argmin(dim=-1, keepdim=True)  # (B, nc, 1)
            value = d.gather(-1, nearest)
            # Fewer than 3 known points: the reference leaves index 0 and an infinite distance.
            nearest = torch.where(torch.isinf(value), 0, nearest)
            dist2[:, start:start + chunk, slot] = value[..., 0]
            idx[:, start:start + chunk, slot] = nearest[..., 0]
            d.scatter_(-1, nearest, float("inf"))
    return dist2, idx


@accepts_numpy
def three_interpolate(features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted sum of neighbour features: features (B, m, C), idx and weight (B, n, K) -> (B, n, C).

    ``out[b, i] = sum_j weight[b, i, j] * features[b, idx[b, i, j]]``, summed in slot order as
    the reference kernel does; K is 3 for PointNet++ (from :func:`three_nn`). Differentiable in
    ``features`` (and in ``weight``, which the reference is not).
    """
    op = "three_interpolate"
    features = check_features(features, op)
    idx = check_index(idx, "idx", op, 3, "(B, n, K)", features.shape[1])
    if not isinstance(weight, torch.Tensor) or not weight.is_floating_point():
        raise ValueError(f"{op}: weight must be a floating-point tensor")
    if weight.shape != idx.shape:
        raise ValueError(f"{op}: weight must have the shape of idx {tuple(idx.shape)}, got {tuple(weight.shape)}")
    check_same_batch(op, features=features, idx=idx, weight=weight)
    weight = weight.to(features.dtype)
    out = None
    for slot in range(idx.shape[2]):
        term = weight[..., slot:slot + 1] * gather_points(features, idx[..., slot])
        out = term if out is None else out + term
    if out is None:  # K == 0: nothing to sum
        out = features.new_zeros((features.shape[0], idx.shape[1], features.shape[2]))
    return out


@accepts_numpy
def interpolate_features(unknown: torch.Tensor, known: torch.Tensor, known_features: torch.Tensor,
                         backend: Backend = "auto") -> torch.Tensor:
    """PointNet++ feature propagation: (B, m, C) features at ``known`` -> (B, n, C) at ``unknown``.

    Inverse-distance weights over the 3 nearest known points, ``w = 1 / (d + 1e-8)`` normalised
    to sum 1, exactly as VoteNet's ``PointnetFPModule``. Differentiable in ``known_features``.
    """
    op = "interpolate_features"
    known_features = check_features(known_features, op)
    if isinstance(known, torch.Tensor) and known_features.shape[:2] != known.shape[:2]:
        raise ValueError(f"{op}: known_features must be (B, m, C) with (B, m) = {tuple(known.shape[:2])} "
                         f"from known, got {tuple(known_features.shape)}")
    dist, idx = three_nn(unknown, known, backend=backend)
    reciprocal = 1.0 / (dist + INVERSE_DISTANCE_EPS)
    weight = reciprocal / reciprocal.sum(dim=-1, keepdim=True)
    return three_interpolate(known_features, idx.to(known_features.device), weight.to(known_features.device))

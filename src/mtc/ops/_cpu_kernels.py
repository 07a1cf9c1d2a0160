"""numba kernels for the CPU paths of :mod:`mtc.ops`.

Every kernel reproduces, index for index, the PointNet++ CUDA kernel it replaces (VoteNet's
``pointnet2`` / MMCV's ``furthest_point_sample``, ``ball_query``, ``three_nn``); the public
functions in :mod:`mtc.ops` hold each of them equal to a vectorised torch twin, and the tests hold
both equal to naive loops.

Exactness rule: a distance is always ``dx * dx + dy * dy + dz * dz`` with ``d* = a - b`` in the
input dtype, evaluated left to right (no fastmath, so LLVM does not fuse into FMAs). The spatial
structures below (k-d leaves for sampling, a uniform grid for ball query) only decide which points
need that expression evaluated; they are conservative by a relative margin (``_SAFETY``) far above
the rounding error of the expression, so the answers do not depend on them.

Kernels work on one cloud (or a slice of its centres) and release the GIL (``nogil=True``): the
callers spread clouds and centre chunks over a thread pool sized by ``torch.get_num_threads()``.
That ran as fast as numba's ``parallel=True`` / ``prange`` (scripts/bench_ops.py prints both),
compiles in under half the time (FPS: ~8 s against ~17.5 s cold on the 2-core dev machine), and
is safe to call from several Python threads at once, which numba's workqueue layer is not.

Arrays come in C-contiguous, float32 or float64 (the caller converts); indices are int64.
``cache=True`` keeps the compiled code across processes (first call per dtype compiles: seconds).
"""

from __future__ import annotations

import math

import numba
import numpy as np

# The float32 distance expression is within ~5 ulp (3e-7 relative) of the exact sum of squares;
# pruning tests keep a margin of 1e-5 relative, so rounding can never make them unsafe.
_SAFETY = 1e-5
# Below this, float32 squares can be subnormal and relative error bounds stop holding: never prune.
_TINY = 1e-30
# The reference kernels initialise the running min-distance of furthest point sampling to 1e10.
FPS_INITIAL_DISTANCE = 1e10


# --------------------------------------------------------------------------------------------
# Furthest point sampling
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _select(points: np.ndarray, perm: np.ndarray, lo: int, hi: int, axis: int, kth: int) -> None:
    """Reorder ``perm[lo:hi]`` so that ``perm[kth]`` holds the kth smallest coordinate along
    ``axis``, no larger ones before it and no smaller ones after it (Wirth's selection).

    Hand-written (like the insertion sort below) because numba's ``np.argsort`` compiles slowly.
    """
    left, right = lo, hi - 1
    while left < right:
        pivot = points[perm[kth], axis]
        i, j = left, right
        while i <= j:
            while points[perm[i], axis] < pivot:
                i += 1
            while pivot < points[perm[j], axis]:
                j -= 1
            if i <= j:
                perm[i], perm[j] = perm[j], perm[i]
                i += 1
                j -= 1
        if j < kth:
            left = i
        if kth < i:
            right = j


@numba.njit(cache=True, nogil=True)
def _insertion_sort(values: np.ndarray, lo: int, hi: int) -> None:
    """Sort ``values[lo:hi]`` ascending in place (leaves are small)."""
    for t in range(lo + 1, hi):
        value = values[t]
        u = t
        while u > lo and values[u - 1] > value:
            values[u] = values[u - 1]
            u -= 1
        values[u] = value


@numba.njit(cache=True, nogil=True)
def _kd_leaves(points: np.ndarray, leaf_size: int):
    """Split one cloud (N, 3) into k-d leaves of at most ``leaf_size`` points.

    Returns ``perm`` (N,) int64 -- point indices grouped by leaf, ascending inside each leaf, so
    that the first maximum met inside a leaf is also the lowest index -- and ``starts`` (L + 1,).
    Splits at the median of the widest side, which keeps leaves compact on surface-like clouds.
    """
    n = points.shape[0]
    leaf_size = max(leaf_size, 1)  # a node is only split when it holds >= 2 points: no empty leaves
    perm = np.arange(n)
    starts = np.empty(n + 1, dtype=np.int64)
    n_leaves = 0
    stack = np.empty((64, 2), dtype=np.int64)  # depth-first: at most ~log2(N) + 1 pending nodes
    stack[0, 0], stack[0, 1] = 0, n
    depth = 1
    while depth > 0:
        depth -= 1
        lo, hi = stack[depth, 0], stack[depth, 1]
        if hi - lo <= leaf_size:
            _insertion_sort(perm, lo, hi)
            starts[n_leaves] = lo
            n_leaves += 1
            continue
        widest, axis = -1.0, 0
        for a in range(3):
            vmin, vmax = np.inf, -np.inf
            for t in range(lo, hi):
                v = points[perm[t], a]
                vmin = min(vmin, v)
                vmax = max(vmax, v)
            if vmax - vmin > widest:
                widest, axis = vmax - vmin, a
        mid = (lo + hi) // 2
        _select(points, perm, lo, hi, axis, mid)
        # Push the upper half first so that leaves come out in spatially coherent order.
        stack[depth, 0], stack[depth, 1] = mid, hi
        stack[depth + 1, 0], stack[depth + 1, 1] = lo, mid
        depth += 2
    starts[n_leaves] = n
    return perm, starts[: n_leaves + 1].copy()


@numba.njit(cache=True, nogil=True)
def fps_cloud(points: np.ndarray, leaf_size: int, out: np.ndarray) -> None:
    """Furthest point sampling of one cloud (N, 3) into ``out`` (num_samples,) int64.

    Same answer as the reference kernel's loop -- ``temp[k] = min(temp[k], d(k, last))`` over all
    k, then the lowest index of the maximum -- but a whole leaf is skipped when its bounding box
    is provably no closer to the last pick than its current largest ``temp``: then no ``temp`` in
    it can drop (``min`` keeps the old value), so skipping changes nothing.
    """
    n, num_samples = points.shape[0], out.shape[0]
    perm, starts = _kd_leaves(points, leaf_size)
    n_leaves = starts.shape[0] - 1
    xs = np.empty(n, dtype=points.dtype)
    ys = np.empty(n, dtype=points.dtype)
    zs = np.empty(n, dtype=points.dtype)
    for t in range(n):
        xs[t], ys[t], zs[t] = points[perm[t], 0], points[perm[t], 1], points[perm[t], 2]
    box_lo = np.empty((n_leaves, 3))
    box_hi = np.empty((n_leaves, 3))
    for leaf in range(n_leaves):
        box_lo[leaf, 0] = box_lo[leaf, 1] = box_lo[leaf, 2] = np.inf
        box_hi[leaf, 0] = box_hi[leaf, 1] = box_hi[leaf, 2] = -np.inf
        for t in range(starts[leaf], starts[leaf + 1]):
            box_lo[leaf, 0] = min(box_lo[leaf, 0], xs[t])
            box_lo[leaf, 1] = min(box_lo[leaf, 1], ys[t])
            box_lo[leaf, 2] = min(box_lo[leaf, 2], zs[t])
            box_hi[leaf, 0] = max(box_hi[leaf, 0], xs[t])
            box_hi[leaf, 1] = max(box_hi[leaf, 1], ys[t])
            box_hi[leaf, 2] = max(box_hi[leaf, 2], zs[t])

    temp = np.full(n, FPS_INITIAL_DISTANCE, dtype=points.dtype)
    leaf_max = np.full(n_leaves, FPS_INITIAL_DISTANCE, dtype=points.dtype)
    leaf_arg = np.empty(n_leaves, dtype=np.int64)  # original index of the leaf's first maximum
    for leaf in range(n_leaves):
        leaf_arg[leaf] = perm[starts[leaf]]

    last = 0
    if num_samples > 0:
        out[0] = 0
    for j in range(1, num_samples):
        qx, qy, qz = points[last, 0], points[last, 1], points[last, 2]
        best = -1.0
        best_index = 0
        for leaf in range(n_leaves):
            bound = leaf_max[leaf]
            if bound >= _TINY:
                gx = max(box_lo[leaf, 0] - qx, 0.0, qx - box_hi[leaf, 0])
                gy = max(box_lo[leaf, 1] - qy, 0.0, qy - box_hi[leaf, 1])
                gz = max(box_lo[leaf, 2] - qz, 0.0, qz - box_hi[leaf, 2])
                prune = (gx * gx + gy * gy + gz * gz) * (1.0 - _SAFETY) >= bound
            else:
                prune = False
            if not prune:
                leaf_best = -1.0
                leaf_best_t = starts[leaf]
                for t in range(starts[leaf], starts[leaf + 1]):
                    dx = xs[t] - qx
                    dy = ys[t] - qy
                    dz = zs[t] - qz
                    d = dx * dx + dy * dy + dz * dz
                    if d < temp[t]:
                        temp[t] = d
                    if temp[t] > leaf_best:
                        leaf_best = temp[t]
                        leaf_best_t = t
                leaf_max[leaf] = leaf_best
                leaf_arg[leaf] = perm[leaf_best_t]
            value = leaf_max[leaf]
            if value > best or (value == best and leaf_arg[leaf] < best_index):
                best = value
                best_index = leaf_arg[leaf]
        last = best_index
        out[j] = last


@numba.njit(cache=True, nogil=True)
def fps_cloud_brute(points: np.ndarray, out: np.ndarray) -> None:
    """The reference loop as it stands (every point, every step): the benchmark's baseline."""
    n, num_samples = points.shape[0], out.shape[0]
    temp = np.full(n, FPS_INITIAL_DISTANCE, dtype=points.dtype)
    last = 0
    if num_samples > 0:
        out[0] = 0
    for j in range(1, num_samples):
        qx, qy, qz = points[last, 0], points[last, 1], points[last, 2]
        best = -1.0
        best_index = 0
        for k in range(n):
            dx = points[k, 0] - qx
            dy = points[k, 1] - qy
            dz = points[k, 2] - qz
            d = dx * dx + dy * dy + dz * dz
            if d < temp[k]:
                temp[k] = d
            if temp[k] > best:
                best = temp[k]
                best_index = k
        last = best_index
        out[j] = last


# --------------------------------------------------------------------------------------------
# Ball query
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def build_grid(points: np.ndarray, cell: float, max_cells: int):
    """A uniform grid over one cloud (N, 3) for radius searches.

    Returns ``origin`` (3,), the cell size actually used, ``dims`` (3,) cells per axis, ``order``
    (N,) point indices grouped by cell and ``cell_start`` (cells + 1,) into ``order``. The
    counting sort is stable, so every cell lists its points in ascending index order. The cell
    grows from ``cell`` (it never shrinks, which keeps a 3x3x3-cell search complete) until the
    grid has at most ``max_cells`` cells, bounding memory for tiny radii over large extents.
    """
    n = points.shape[0]
    origin = np.full(3, np.inf)
    top = np.full(3, -np.inf)
    for t in range(n):
        for a in range(3):
            origin[a] = min(origin[a], points[t, a])
            top[a] = max(top[a], points[t, a])
    while True:
        total = 1.0
        for a in range(3):
            total *= math.floor((top[a] - origin[a]) / cell) + 1.0
        if total <= max_cells:
            break
        cell *= 1.25
    dims = np.empty(3, dtype=np.int64)
    for a in range(3):
        dims[a] = int(math.floor((top[a] - origin[a]) / cell)) + 1
    cell_of = np.empty(n, dtype=np.int64)
    cell_start = np.zeros(dims[0] * dims[1] * dims[2] + 1, dtype=np.int64)
    for t in range(n):
        cx = min(int(math.floor((points[t, 0] - origin[0]) / cell)), dims[0] - 1)
        cy = min(int(math.floor((points[t, 1] - origin[1]) / cell)), dims[1] - 1)
        cz = min(int(math.floor((points[t, 2] - origin[2]) / cell)), dims[2] - 1)
        cell_of[t] = (cx * dims[1] + cy) * dims[2] + cz
        cell_start[cell_of[t] + 1] += 1
    for c in range(cell_start.shape[0] - 1):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    order = np.empty(n, dtype=np.int64)
    for t in range(n):
        order[fill[cell_of[t]]] = t
        fill[cell_of[t]] += 1
    return origin, cell, dims, order, cell_start


@numba.njit(cache=True, nogil=True)
def _axis_range(value: float, lo: float, cell: float, dim: int):
    """Cells [first, last] along one axis that can hold a point closer than one cell to ``value``.

    Empty (first > last) when the centre is more than a cell outside the cloud; clamped before
    the int conversion so that far-away centres cannot overflow it.
    """
    f = math.floor((value - lo) / cell)
    first = min(max(f - 1.0, 0.0), float(dim))
    last = max(min(f + 1.0, dim - 1.0), -1.0)
    return int(first), int(last)


@numba.njit(cache=True, nogil=True)
def _query_one_centre(points, order, cell_start, lo, cell, dims, centre, radius2, out) -> None:
    """The first ``k = len(out)`` indices, ascending, with ``d2 < radius2``; padded like the reference.

    ``out`` arrives zeroed (the reference's zero-initialised output when nothing is in range).
    Hits are kept sorted in ``out``; once ``k`` are held, the rest of a cell (ascending indices)
    is skipped from the first index above the current k-th, before any distance is computed.
    """
    k = out.shape[0]
    x0, x1 = _axis_range(centre[0], lo[0], cell, dims[0])
    y0, y1 = _axis_range(centre[1], lo[1], cell, dims[1])
    z0, z1 = _axis_range(centre[2], lo[2], cell, dims[2])
    count = 0
    for cx in range(x0, x1 + 1):
        for cy in range(y0, y1 + 1):
            for cz in range(z0, z1 + 1):
                c = (cx * dims[1] + cy) * dims[2] + cz
                for t in range(cell_start[c], cell_start[c + 1]):
                    index = order[t]
                    if count == k and index > out[k - 1]:
                        break
                    dx = centre[0] - points[index, 0]
                    dy = centre[1] - points[index, 1]
                    dz = centre[2] - points[index, 2]
                    d2 = dx * dx + dy * dy + dz * dz
                    if d2 < radius2:
                        # insertion into the sorted hits; when full, the largest falls off
                        slot = min(count, k - 1)
                        while slot > 0 and out[slot - 1] > index:
                            out[slot] = out[slot - 1]
                            slot -= 1
                        out[slot] = index
                        count = min(count + 1, k)
    if 0 < count < k:
        out[count:] = out[0]


@numba.njit(cache=True, nogil=True)
def ball_query_centres(points, origin, cell, dims, order, cell_start, centres, radius2, out) -> None:
    """Ball query of centres (S, 3) against one gridded cloud (``build_grid``) into ``out`` (S, k).

    ``radius2`` is the squared radius in the input dtype; ``out`` must arrive zeroed.
    """
    for s in range(centres.shape[0]):
        _query_one_centre(points, order, cell_start, origin, cell, dims, centres[s], radius2, out[s])


@numba.njit(cache=True, nogil=True)
def ball_query_centres_brute(points, centres, radius2, out) -> None:
    """The reference loop as it stands (scan in index order, stop at k hits): benchmark baseline."""
    n, k = points.shape[0], out.shape[1]
    for s in range(centres.shape[0]):
        cx, cy, cz = centres[s, 0], centres[s, 1], centres[s, 2]
        count = 0
        for t in range(n):
            dx = cx - points[t, 0]
            dy = cy - points[t, 1]
            dz = cz - points[t, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < radius2:
                if count == 0:
                    out[s, :] = t
                out[s, count] = t
                count += 1
                if count == k:
                    break


# --------------------------------------------------------------------------------------------
# Three nearest neighbours
# --------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def three_nn_points(unknown: np.ndarray, known: np.ndarray, dist2: np.ndarray, idx: np.ndarray) -> None:
    """unknown (n, 3) against known (m, 3) of one cloud -> squared distances and indices (n, 3).

    The reference's insertion with strict ``<``: equal distances keep the lower index first;
    with fewer than 3 known points the missing slots hold index 0 and distance +inf.
    """
    for i in range(unknown.shape[0]):
        ux, uy, uz = unknown[i, 0], unknown[i, 1], unknown[i, 2]
        best1 = best2 = best3 = np.inf
        i1 = i2 = i3 = 0
        for k in range(known.shape[0]):
            dx = ux - known[k, 0]
            dy = uy - known[k, 1]
            dz = uz - known[k, 2]
            d = dx * dx + dy * dy + dz * dz
            if d < best1:
                best3, i3 = best2, i2
                best2, i2 = best1, i1
                best1, i1 = d, k
            elif d < best2:
                best3, i3 = best2, i2
                best2, i2 = d, k
            elif d < best3:
                best3, i3 = d, k
        dist2[i, 0], dist2[i, 1], dist2[i, 2] = best1, best2, best3
        idx[i, 0], idx[i, 1], idx[i, 2] = i1, i2, i3

"""numba kernels for the CPU paths of the geometry module.

Each kernel has a torch twin in the public function that calls it; the tests hold the two equal.
The torch versions run on every device; these only where the data is in CPU memory, where a
compiled loop beats broadcast tensor arithmetic by an order of magnitude (no (N, M) temporaries,
early exit on the cheap z test). ``cache=True`` keeps the compiled code across processes.

Every kernel decides containment with the one :func:`_inside` test, inlined, so all of them agree
bit for bit with :func:`points_in_boxes_kernel` (and, through the tests, with the torch twin).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def _inside(px, py, pz, boxes: np.ndarray, j: int, cos, sin, eps: float) -> bool:
    """Point (px, py, pz) in box ``j`` (faces included). Each test is written as "not within", so a
    NaN coordinate, which compares False to every bound, is outside every box, as in the torch twin
    (it was inside every box here, and in no box there)."""
    if not abs(pz - boxes[j, 2]) <= boxes[j, 5] / 2 + eps:
        return False
    ox = px - boxes[j, 0]
    oy = py - boxes[j, 1]
    if not abs(ox * cos + oy * sin) <= boxes[j, 3] / 2 + eps:
        return False
    if not abs(oy * cos - ox * sin) <= boxes[j, 4] / 2 + eps:
        return False
    return True


@numba.njit(cache=True, nogil=True)
def _yaw_cos_sin(boxes: np.ndarray):
    m = boxes.shape[0]
    cos = np.empty(m)
    sin = np.empty(m)
    for j in range(m):
        cos[j] = math.cos(boxes[j, 6])
        sin[j] = math.sin(boxes[j, 6])
    return cos, sin


@numba.njit(cache=True, nogil=True)
def points_in_boxes_kernel(points: np.ndarray, boxes: np.ndarray, eps: float) -> np.ndarray:
    """points (N, >=3), boxes (M, 7), both float32/float64 -> (N, M) bool."""
    n, m = points.shape[0], boxes.shape[0]
    out = np.zeros((n, m), dtype=np.bool_)
    cos, sin = _yaw_cos_sin(boxes)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for j in range(m):
            out[i, j] = _inside(px, py, pz, boxes, j, cos[j], sin[j], eps)
    return out


@numba.njit(cache=True, nogil=True)
def first_box_kernel(points: np.ndarray, boxes: np.ndarray, eps: float) -> np.ndarray:
    """(N,) int64: the first box (in the order of ``boxes``) that contains each point, -1 for none.
    Stops at that box: no (N, M) matrix, and a point in a box tests no box after it."""
    n, m = points.shape[0], boxes.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    cos, sin = _yaw_cos_sin(boxes)
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for j in range(m):
            if _inside(px, py, pz, boxes, j, cos[j], sin[j], eps):
                out[i] = j
                break
    return out


@numba.njit(cache=True, nogil=True)
def boxes_holding_kernel(points: np.ndarray, boxes: np.ndarray, eps: float, at_least: int) -> np.ndarray:
    """(M,) bool: box ``j`` contains at least ``at_least`` points. Each box stops counting there."""
    n, m = points.shape[0], boxes.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    cos, sin = _yaw_cos_sin(boxes)
    for j in range(m):
        count = 0
        if count >= at_least:
            out[j] = True
            continue
        for i in range(n):
            if _inside(points[i, 0], points[i, 1], points[i, 2], boxes, j, cos[j], sin[j], eps):
                count += 1
                if count >= at_least:
                    out[j] = True
                    break
    return out


@numba.njit(cache=True, nogil=True)
def first_points_in_boxes_kernel(points: np.ndarray, boxes: np.ndarray, eps: float, limit: int):
    """Per box: how many points it contains, and the first ``limit`` of them in point order.

    Returns (index (M, limit) int64, -1 past the count; count (M,) int64).
    """
    n, m = points.shape[0], boxes.shape[0]
    index = np.full((m, limit), -1, dtype=np.int64)
    count = np.zeros(m, dtype=np.int64)
    cos, sin = _yaw_cos_sin(boxes)
    for j in range(m):
        found = 0
        for i in range(n):
            if _inside(points[i, 0], points[i, 1], points[i, 2], boxes, j, cos[j], sin[j], eps):
                if found < limit:
                    index[j, found] = i
                found += 1
        count[j] = found
    return index, count

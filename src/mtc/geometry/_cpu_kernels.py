"""numba kernels for the CPU paths of the geometry module.

Each kernel has a torch twin in the public function that calls it; the tests hold the two equal.
The torch versions run on every device; these only where the data is in CPU memory, where a
compiled loop beats broadcast tensor arithmetic by an order of magnitude (no (N, M) temporaries,
early exit on the cheap z test). ``cache=True`` keeps the compiled code across processes.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def points_in_boxes_kernel(points: np.ndarray, boxes: np.ndarray, eps: float) -> np.ndarray:
    """points (N, >=3), boxes (M, 7), both float32/float64 -> (N, M) bool."""
    n, m = points.shape[0], boxes.shape[0]
    out = np.zeros((n, m), dtype=np.bool_)
    cos = np.empty(m)
    sin = np.empty(m)
    for j in range(m):
        cos[j] = math.cos(boxes[j, 6])
        sin[j] = math.sin(boxes[j, 6])
    for i in range(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for j in range(m):
            if abs(pz - boxes[j, 2]) > boxes[j, 5] / 2 + eps:
                continue
            ox = px - boxes[j, 0]
            oy = py - boxes[j, 1]
            if abs(ox * cos[j] + oy * sin[j]) > boxes[j, 3] / 2 + eps:
                continue
            if abs(oy * cos[j] - ox * sin[j]) > boxes[j, 4] / 2 + eps:
                continue
            out[i, j] = True
    return out

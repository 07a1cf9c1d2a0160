"""2D segmentation ground truth generated from 3D boxes (paper §3.3 and supplement).

The rule, per depth point first and then per pixel:

1. A depth point inside exactly one box of the 10 evaluated classes takes that class
   (segmentation label ``class index + 1``); inside none it is background (0); inside two or more
   it is ignored (255). Boxes of other classes (lamp, ottoman, ...) never reach this code: the
   reader drops them, so their points count as background, as in the paper's labels.
2. A pixel takes the label of the depth points that land on it (the pixel whose centre is nearest
   the projection). In the real data each pixel has at most one point. Where several points fall on
   one pixel (synthetic data, re-projected or merged clouds) the pixel keeps their label only if
   they all agree; any disagreement -- two classes, or a class and background -- makes it ignore.
3. A pixel with no depth point is ignored.

"Inside" includes the faces (``points_in_boxes``), with no tolerance.
"""

from __future__ import annotations

import numpy as np

from ..geometry import points_in_boxes
from .classes import SEG_BACKGROUND, SEG_IGNORE


def point_seg_labels(points: np.ndarray, boxes: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(N, 3+) points, (M, 7) boxes, (M,) class indices -> (N,) uint8 segmentation labels (rule 1)."""
    n = len(points)
    if len(boxes) == 0:
        return np.full(n, SEG_BACKGROUND, dtype=np.uint8)
    inside = points_in_boxes(np.ascontiguousarray(points[:, :3], dtype=np.float32),
                             np.ascontiguousarray(boxes, dtype=np.float32))  # (N, M)
    # One pass per box over contiguous columns: numpy's row-wise sum/argmax of an (N, M) bool
    # array with small M costs 3x more.
    columns = np.ascontiguousarray(inside.T)
    count = np.zeros(n, dtype=np.uint16)
    out = np.full(n, SEG_BACKGROUND, dtype=np.uint8)
    for column, label in zip(columns, np.asarray(labels, dtype=np.int64)):
        count += column
        out[column] = label + 1
    out[count > 1] = SEG_IGNORE
    return out


def rasterize_labels(pixels: np.ndarray, point_labels: np.ndarray, height: int, width: int) -> np.ndarray:
    """Rules 2 and 3: (N, 2) integer pixels (u, v), (N,) labels -> (H, W) uint8 label image.

    Pixels outside the image are an error of the caller (the reader checks projection first).
    """
    flat = _flat_pixel_index(pixels, width)
    size = height * width
    out = np.full(size, SEG_IGNORE, dtype=np.uint8)
    hits = np.bincount(flat, minlength=size)
    if hits.max(initial=0) <= 1:  # one point per pixel, as in real SUN RGB-D: a plain scatter
        out[flat] = point_labels
        return out.reshape(height, width)
    lowest = np.full(size, 256, dtype=np.int32)
    highest = np.full(size, -1, dtype=np.int32)
    np.minimum.at(lowest, flat, point_labels.astype(np.int32))
    np.maximum.at(highest, flat, point_labels.astype(np.int32))
    agreed = (highest >= 0) & (lowest == highest)
    out[agreed] = lowest[agreed].astype(np.uint8)
    return out.reshape(height, width)


def _flat_pixel_index(pixels: np.ndarray, width: int) -> np.ndarray:
    return pixels[:, 1].astype(np.int64) * width + pixels[:, 0].astype(np.int64)


def rasterize_depth(pixels: np.ndarray, depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 2) integer pixels, (N,) camera depth -> (H, W) float32 depth image, 0 where no point.

    Where several points share a pixel the nearest one wins, as a depth sensor would see it.
    """
    flat = _flat_pixel_index(pixels, width)
    out = np.full(height * width, np.inf, dtype=np.float32)
    np.minimum.at(out, flat, depth.astype(np.float32))
    out[np.isinf(out)] = 0.0
    return out.reshape(height, width)


def seg_gt_from_boxes(points: np.ndarray, pixels: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                      height: int, width: int) -> np.ndarray:
    """The full rule: (H, W) uint8 segmentation GT from the scene's depth points and 3D boxes."""
    return rasterize_labels(pixels, point_seg_labels(points, boxes, labels), height, width)

"""A scene's point cloud with its predicted boxes, as one coloured PLY (open3d) that any viewer opens.

A PLY point cloud cannot hold lines, so the box wireframes are drawn *as points*: each of a box's 12
edges (:data:`mtc.geometry.BOX_EDGES` over the corners of :func:`mtc.geometry.box_corners`) is
sampled every ``edge_step`` metres (both ends included). One file per scene, vertices in this order:

1. the scene's N points, in the order given (upright depth xyz), coloured by the predicted class of
   the box they lie in (:func:`mtc.geometry.points_in_boxes`, faces included; a point in several
   boxes takes the class of the highest-scoring one), :data:`OUTSIDE_GREY` outside every box;
2. then the edge samples of each box in turn, in the box's class colour.

Colours are :func:`mtc.viz.draw.class_colour` (the segmentation palette, so a class has the same
colour in the PNG figures), stored as 8-bit RGB. A file that is read back therefore starts with the
scene's points, unchanged in order (float64 xyz as open3d writes them).
"""

from __future__ import annotations

import functools
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from ..geometry import BOX_EDGES, box_corners, points_in_boxes
from ..io import atomic_write_bytes
from .draw import class_colour

__all__ = ["OUTSIDE_GREY", "DEFAULT_EDGE_STEP", "point_colours", "box_wireframe_points", "ply_writer_missing",
           "write_scene_ply"]

OUTSIDE_GREY = (128, 128, 128)
DEFAULT_EDGE_STEP = 0.01  # metres between the points that draw a box edge


def _boxes(boxes, labels, scores) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    scores = np.ones(len(boxes)) if scores is None else np.asarray(scores, dtype=np.float64).reshape(-1)
    if not len(boxes) == len(labels) == len(scores):
        raise ValueError(f"{len(boxes)} boxes, {len(labels)} labels and {len(scores)} scores: one of each per box")
    if not np.isfinite(boxes).all():
        raise ValueError("boxes contain non-finite values")
    return boxes, labels, scores


def point_colours(points: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                  scores: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) uint8 colours of (N, 3+) points: the class colour of the best-scoring box each lies in, else grey."""
    points = np.asarray(points, dtype=np.float64)
    boxes, labels, scores = _boxes(boxes, labels, scores)
    colours = np.tile(np.asarray(OUTSIDE_GREY, dtype=np.uint8), (len(points), 1))
    if len(boxes) == 0 or len(points) == 0:
        return colours
    inside = np.asarray(points_in_boxes(points[:, :3], boxes))  # (N, M)
    best = np.where(inside, scores[None, :], -np.inf).argmax(1)
    palette = np.array([class_colour(int(label)) for label in labels], dtype=np.uint8)
    hit = inside.any(1)
    colours[hit] = palette[best[hit]]
    return colours


def box_wireframe_points(boxes: np.ndarray, edge_step: float = DEFAULT_EDGE_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Points along every edge of (M, 7) boxes, ``edge_step`` metres apart or closer, ends included:
    (E, 3) xyz and (E,) the index of the box each belongs to, box after box, edge after edge."""
    if not edge_step > 0:
        raise ValueError(f"edge_step must be > 0 metres, got {edge_step}")
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    xyz, owner = [], []
    for index, corners in enumerate(box_corners(boxes)):
        for i, j in BOX_EDGES:
            count = max(2, int(np.ceil(np.linalg.norm(corners[j] - corners[i]) / edge_step)) + 1)
            t = np.linspace(0.0, 1.0, count)[:, None]
            xyz.append(corners[i] + t * (corners[j] - corners[i]))
            owner.append(np.full(count, index))
    if not xyz:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(xyz), np.concatenate(owner)


@functools.lru_cache(maxsize=1)
def ply_writer_missing() -> str | None:
    """Why :func:`write_scene_ply` cannot run here (open3d does not import), or None. Asked before a
    training, so that a machine without open3d (its wheels lag new Pythons; it needs libusb-1.0)
    learns it in seconds, not at the figures after the fit. The import is tried in a child process,
    once per process: open3d's native libraries (and ~1 s of import) stay out of a training that
    forks its data loaders next."""
    try:
        result = subprocess.run([sys.executable, "-c", "import open3d"], capture_output=True, text=True,
                                timeout=300)
    except (OSError, subprocess.SubprocessError) as error:
        return f"{type(error).__name__}: {error}"
    if result.returncode == 0:
        return None
    lines = result.stderr.strip().splitlines()
    return lines[-1] if lines else f"`import open3d` exited with status {result.returncode}"


def write_scene_ply(path: str | Path, points: np.ndarray, boxes: np.ndarray, labels: np.ndarray,
                    scores: np.ndarray | None = None, edge_step: float = DEFAULT_EDGE_STEP) -> Path:
    """Write the scene's PLY (module docstring: points first, then the box edges) atomically; returns the path."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+) with xyz first, got shape {points.shape}")
    boxes, labels, scores = _boxes(boxes, labels, scores)
    edges, owner = box_wireframe_points(boxes, edge_step)
    palette = np.array([class_colour(int(label)) for label in labels], dtype=np.uint8).reshape(-1, 3)
    xyz = np.concatenate([points[:, :3], edges])
    colours = np.concatenate([point_colours(points, boxes, labels, scores), palette[owner]])
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.colors = o3d.utility.Vector3dVector(colours.astype(np.float64) / 255.0)
    path = Path(path)
    # open3d writes to a file name only: write beside nothing that matters, then publish atomically.
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder) / "scene.ply"
        if not o3d.io.write_point_cloud(str(scratch), cloud, write_ascii=False, compressed=False):
            raise OSError(f"{path}: open3d could not write the point cloud")
        return atomic_write_bytes(path, scratch.read_bytes())

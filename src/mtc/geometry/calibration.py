"""SUN RGB-D calibration: upright depth <-> (tilted) camera <-> pixel.

Coordinate systems
------------------
* **upright depth** (the points, the boxes): x right, y forward, z up; gravity-aligned.
* **tilted depth**: the same axes but attached to the camera, ``upright = Rtilt @ tilted``.
* **camera**: x right, y down, z forward (OpenCV): ``camera = (x, -z, y)`` of tilted depth.
* **pixel**: ``(u, v)`` = (column, row), **0-based**, the centre of pixel ``[row, col]`` at integer
  ``(col, row)``. The calib files' K produces MATLAB's 1-based pixels; we subtract 1 so that a
  depth point lands exactly on the array index it was measured at (tested on the real scenes).

The calib file is two lines of 9 numbers: Rtilt, then K, each in column-major (MATLAB) order.

The functions take ``Rtilt`` and ``K`` explicitly (torch, batched with leading dimensions, or
numpy) so that the augmented calibrations of a batch project exactly like the raw ones.
``Rtilt`` may be any invertible 3x3 matrix: augmentation folds flips, rotations and scales of
the points into it (see :mod:`mtc.data.transforms`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .boxes import accepts_numpy

# MATLAB's K yields 1-based pixel coordinates.
MATLAB_PIXEL_OFFSET = 1.0


@accepts_numpy
def depth_to_camera(points: torch.Tensor, Rtilt: torch.Tensor) -> torch.Tensor:
    """(..., N, 3+) upright depth points -> (..., N, 3) camera coordinates (x right, y down, z forward)."""
    # upright = Rtilt @ tilted, so tilted = Rtilt^-1 @ upright; in row vectors p @ Rtilt^-T.
    # The inverse (not the transpose) keeps augmented, non-orthogonal Rtilts exact too.
    tilted = points[..., :3] @ torch.linalg.inv(Rtilt).transpose(-1, -2)
    return torch.stack([tilted[..., 0], -tilted[..., 2], tilted[..., 1]], -1)


@accepts_numpy
def camera_to_depth(camera: torch.Tensor, Rtilt: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`depth_to_camera`."""
    tilted = torch.stack([camera[..., 0], camera[..., 2], -camera[..., 1]], -1)
    return tilted @ Rtilt.transpose(-1, -2)


@accepts_numpy
def camera_to_pixel(camera: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., N, 3) camera points -> ((..., N, 2) 0-based pixel (u, v), (..., N) depth along the optical axis)."""
    homogeneous = camera @ K.transpose(-1, -2)
    depth = homogeneous[..., 2]
    uv = homogeneous[..., :2] / depth[..., None] - MATLAB_PIXEL_OFFSET
    return uv, depth


@accepts_numpy
def pixel_to_camera(uv: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """((..., N, 2) 0-based pixels, (..., N) depth) -> (..., N, 3) camera points."""
    ones = torch.ones_like(depth)
    homogeneous = torch.stack([uv[..., 0] + MATLAB_PIXEL_OFFSET, uv[..., 1] + MATLAB_PIXEL_OFFSET, ones], -1)
    rays = homogeneous @ torch.linalg.inv(K).transpose(-1, -2)
    return rays * depth[..., None]


# camera = DEPTH_TO_CAMERA_AXES @ tilted: (x, y, z) -> (x, -z, y).
_DEPTH_TO_CAMERA_AXES = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))


@accepts_numpy
def projection_matrix(Rtilt: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) matrix P with ``[u w, v w, w] = P @ upright point`` (1-based u, v; w = camera depth)."""
    axes = torch.tensor(_DEPTH_TO_CAMERA_AXES, dtype=Rtilt.dtype, device=Rtilt.device)
    return K @ axes @ torch.linalg.inv(Rtilt)


@accepts_numpy
def depth_to_pixel(points: torch.Tensor, Rtilt: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., N, 3+) upright depth points -> (0-based pixels (..., N, 2), depth (..., N)).

    One 3x3 product per point (:func:`projection_matrix`), the same as
    ``camera_to_pixel(depth_to_camera(points))`` but an order of magnitude faster on a 250k cloud.
    """
    homogeneous = points[..., :3] @ projection_matrix(Rtilt, K).transpose(-1, -2)
    depth = homogeneous[..., 2]
    return homogeneous[..., :2] / depth[..., None] - MATLAB_PIXEL_OFFSET, depth


@accepts_numpy
def pixel_to_depth(uv: torch.Tensor, depth: torch.Tensor, Rtilt: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project 0-based pixels with their depth to upright depth points (..., N, 3)."""
    return camera_to_depth(pixel_to_camera(uv, depth, K), Rtilt)


class CalibrationError(ValueError):
    """A calib file that cannot be read; the message names the file."""


@dataclass(frozen=True)
class Calibration:
    """One scene's calibration as numpy arrays (float64); see the module docstring for the frames."""

    Rtilt: np.ndarray
    K: np.ndarray

    def __post_init__(self) -> None:
        for name in ("Rtilt", "K"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3, 3) or not np.isfinite(value).all():
                raise CalibrationError(f"{name} must be a finite 3x3 matrix, got {value.shape}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_file(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as error:
            raise CalibrationError(f"{path}: cannot read calibration ({error.strerror or error})") from error
        return cls.from_bytes(data, path)

    @classmethod
    def from_bytes(cls, data: bytes, path: str | Path) -> "Calibration":
        """A calib file's contents, read elsewhere (the reader hashes the same bytes); ``path`` names
        it in errors."""
        try:
            lines = [line.split() for line in data.decode("utf-8-sig").splitlines() if line.strip()]
        except UnicodeDecodeError as error:
            raise CalibrationError(f"{path}: calibration is not a text file") from error
        if len(lines) < 2:
            raise CalibrationError(f"{path}: expected 2 lines (Rtilt, K), found {len(lines)}")
        matrices = []
        for name, line in zip(("Rtilt", "K"), lines[:2]):
            if len(line) != 9:
                raise CalibrationError(f"{path}: {name} line has {len(line)} values, expected 9")
            try:
                values = np.array([float(v) for v in line], dtype=np.float64)
            except ValueError as error:
                raise CalibrationError(f"{path}: {name} line is not numeric ({error})") from error
            if not np.isfinite(values).all():
                raise CalibrationError(f"{path}: {name} has non-finite values")
            matrices.append(values.reshape(3, 3, order="F"))
        if abs(np.linalg.det(matrices[0])) < 1e-6 or abs(np.linalg.det(matrices[1])) < 1e-9:
            raise CalibrationError(f"{path}: Rtilt or K is singular")
        return cls(Rtilt=matrices[0], K=matrices[1])

    def to_text(self) -> str:
        """The calib file's text (column-major, as MATLAB writes it)."""
        fmt = lambda m: " ".join(f"{v:.10g}" for v in m.reshape(-1, order="F"))  # noqa: E731
        return f"{fmt(self.Rtilt)}\n{fmt(self.K)}\n"

    def depth_to_pixel(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """float64 numpy; float32 points are projected in float64 too (sub-pixel exactness)."""
        return depth_to_pixel(np.asarray(points, dtype=np.float64), self.Rtilt, self.K)

    def pixel_to_depth(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        return pixel_to_depth(np.asarray(uv, dtype=np.float64), np.asarray(depth, dtype=np.float64),
                              self.Rtilt, self.K)

    def depth_to_camera(self, points: np.ndarray) -> np.ndarray:
        return depth_to_camera(np.asarray(points, dtype=np.float64), self.Rtilt)

    def camera_to_depth(self, camera: np.ndarray) -> np.ndarray:
        return camera_to_depth(np.asarray(camera, dtype=np.float64), self.Rtilt)

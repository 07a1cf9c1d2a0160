"""The scene cache ``mtc-data cache`` writes, so that loading a scene is a few ``np.load`` calls.

* ``CACHE/points/000001.npy`` -- the depth .mat's ``instance`` array unchanged (N x 6 float32).
  ``scipy.io.loadmat`` of a 250k-point cloud takes ~100 ms, ``np.load`` ~2 ms.
* ``CACHE/maps_v2/000001.npz`` (``maps_v1`` for v1 labels) -- the scene's 2D GT mask (uint8) and
  depth image (float32 metres) at native resolution, which otherwise cost a projection of every
  depth point and a points-in-boxes test (~30 ms). Each file records the SHA-1 of the label file
  and :data:`MAPS_FORMAT` it was computed from; the reader ignores a file whose labels or format
  changed since, so an edited label never meets a stale mask.

The reader uses a cached file when it is there. Files are written atomically (temporary file, then
rename), so an interrupted run leaves either the old file or the new one, never a truncated one.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

from ..io import atomic_write


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path, "wb") as stream:
        np.save(stream, array)


# Bump when the 2D GT rule (mtc.data.seg_gt) or the map encoding changes: old maps are then ignored.
MAPS_FORMAT = 1


def label_digest(label_bytes: bytes) -> str:
    return hashlib.sha1(label_bytes).hexdigest()


class PointCache:
    def __init__(self, root: str | Path):
        self.root = Path(root)

    def maps_path(self, scene_id: str, label_version: str) -> Path:
        return self.root / f"maps_{label_version}" / f"{int(scene_id):06d}.npz"

    def load_maps(self, scene_id: str, label_version: str, digest: str) -> tuple[np.ndarray, np.ndarray] | None:
        """(seg GT uint8 (H, W), depth image float32 (H, W)) if cached for exactly these labels, else None."""
        path = self.maps_path(scene_id, label_version)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as content:
                if str(content["label_sha1"]) != digest or int(content["format"]) != MAPS_FORMAT:
                    return None
                return content["seg_gt"], content["depth"]
        except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as error:
            from .errors import DataError

            raise DataError(f"cached 2D maps are corrupt ({error}); delete the file or rerun `mtc-data cache`",
                            scene_id, path) from error

    def save_maps(self, scene_id: str, label_version: str, digest: str, seg_gt: np.ndarray,
                  depth: np.ndarray) -> Path:
        path = self.maps_path(scene_id, label_version)
        with atomic_write(path, "wb") as stream:
            np.savez(stream, seg_gt=np.ascontiguousarray(seg_gt, dtype=np.uint8),
                     depth=np.ascontiguousarray(depth, dtype=np.float32), label_sha1=np.array(digest),
                     format=np.array(MAPS_FORMAT))
        return path

    def path(self, scene_id: str) -> Path:
        return self.root / "points" / f"{int(scene_id):06d}.npy"

    def load(self, scene_id: str) -> np.ndarray | None:
        path = self.path(scene_id)
        if not path.is_file():
            return None
        try:
            return np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as error:
            from .errors import DataError

            raise DataError(f"cached point cloud is corrupt ({error}); delete it or rerun `mtc-data cache`",
                            scene_id, path) from error

    def save(self, scene_id: str, points: np.ndarray) -> Path:
        path = self.path(scene_id)
        atomic_save_npy(path, np.ascontiguousarray(points, dtype=np.float32))
        return path

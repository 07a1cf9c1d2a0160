"""The point-cloud cache: each scene's depth .mat once converted to a plain ``.npy``.

``scipy.io.loadmat`` of a 250k-point SUN RGB-D cloud takes tens of milliseconds; ``np.load`` of the
same float32 array a few. ``mtc-data cache ROOT`` writes ``CACHE/points/000001.npy`` (N x 6 float32,
the ``instance`` array unchanged) for every scene of both splits; the reader uses a cached file when
it exists. Files are written atomically (temporary file, then rename), so an interrupted run leaves
either the old file or the new one, never a truncated one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_write


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path, "wb") as stream:
        np.save(stream, array)


class PointCache:
    def __init__(self, root: str | Path):
        self.root = Path(root)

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

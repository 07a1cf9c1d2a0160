"""The scene cache ``mtc-data cache`` writes, so that loading a scene is a few ``np.load`` calls.

* ``CACHE/points/000001.npy`` -- the depth .mat's ``instance`` array unchanged (N x 6 float32).
  ``scipy.io.loadmat`` of a 250k-point cloud takes ~100 ms, ``np.load`` ~2 ms. Beside it,
  ``000001.source.json`` records the .mat it was read from: size, modification time and SHA-1, and
  when that was taken. The reader uses a cloud only while its .mat is unchanged (see
  :meth:`PointCache.status`), so a replaced depth file never meets a stale cloud; a cloud whose .mat
  is gone is the only copy and is used as it is.
* ``CACHE/maps_v2/000001.npz`` (``maps_v1`` for v1 labels) -- the scene's 2D GT mask (uint8) and
  depth image (float32 metres) at native resolution, which otherwise cost a projection of every
  depth point and a points-in-boxes test (~30 ms). Each file records :data:`MAPS_FORMAT` and the
  key of the files it was computed from (:func:`maps_source_key`: the SHA-1s of the label, calibration
  and depth files); the reader ignores a file whose key or format changed since, so an edited
  label, calibration or depth file never meets a stale mask.

Files are written atomically (temporary file, then rename), so an interrupted run leaves either the
old file or the new one, never a truncated one.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..io import ARRAY_FILE_ERRORS, atomic_write, atomic_write_text

log = logging.getLogger(__name__)


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    with atomic_write(path, "wb") as stream:
        np.save(stream, array)


# Bump when the 2D GT rule (mtc.data.seg_gt) or the map encoding changes: old maps are then ignored.
# 2: keyed on the label, calibration and depth files (1 was keyed on the label file alone).
MAPS_FORMAT = 2


def bytes_sha1(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


def maps_source_key(label_sha1: str, calib_sha1: str, depth_sha1: str) -> str:
    """The identity of a scene's 2D maps: they follow from its labels, calibration and depth points."""
    return hashlib.sha1(f"labels {label_sha1} calib {calib_sha1} depth {depth_sha1}".encode()).hexdigest()


def file_digest(path: Path) -> str:
    digest = hashlib.sha1()
    with open(path, "rb") as stream:  # hashlib.file_digest is Python 3.11+
        for chunk in iter(lambda: stream.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


# What PointCache.status says of a scene's cached cloud, and whether the reader uses it.
CURRENT = "current"        # the .mat has the recorded size and mtime: used
COPIED = "copied"          # the .mat's mtime changed (a copy, a checkout) but its bytes did not: used
NO_SOURCE = "no source"    # the .mat is gone; the cloud is the only copy: used
STALE = "stale"            # the .mat's bytes changed since the cloud was written: not used
UNRECORDED = "unrecorded"  # no record of its .mat (written before mtc kept one): not used
ABSENT = "absent"          # no cached cloud
USABLE = (CURRENT, COPIED, NO_SOURCE)

# A .mat modified within a file-timestamp tick of when its record was taken can keep the recorded
# size and mtime with other bytes (git's "racy clean" entries). Such a record's stamp is not trusted:
# the file is hashed, once per process (a handful of scenes: those cached within 2 s of being
# written). 2 s is the coarsest common granularity (FAT); ext4 and NFS tick in milliseconds.
RACY_WINDOW_NS = 2 * 10**9


class PointCache:
    def __init__(self, root: str | Path):
        self.root = Path(root)
        # Per scene, the (size, mtime_ns) of a .mat whose SHA-1 matched the record, and when that stat
        # was taken: a dataset copied without its mtimes is hashed once per process, not on every
        # epoch's read, and refresh_record re-stamps the record with what was verified.
        self._verified: dict[str, tuple[tuple[int, int], int]] = {}
        # load() logs the first cloud it cannot use; `mtc-data check` counts them instead.
        self.warn_unused = True

    def maps_path(self, scene_id: str, label_version: str) -> Path:
        return self.root / f"maps_{label_version}" / f"{int(scene_id):06d}.npz"

    def load_maps(self, scene_id: str, label_version: str, key: str | None) -> tuple[np.ndarray, np.ndarray] | None:
        """(seg GT uint8 (H, W), depth image float32 (H, W)) if cached for exactly the files of
        :func:`maps_source_key` ``key``, else None (also for a None key: source files of unknown identity)."""
        path = self.maps_path(scene_id, label_version)
        if key is None or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as content:
                if int(content["format"]) != MAPS_FORMAT or str(content["key"]) != key:
                    return None
                return content["seg_gt"], content["depth"]
        except ARRAY_FILE_ERRORS as error:
            from .errors import DataError

            raise DataError(f"cached 2D maps are corrupt ({error}); delete the file or rerun `mtc-data cache`",
                            scene_id, path) from error

    def save_maps(self, scene_id: str, label_version: str, key: str, seg_gt: np.ndarray,
                  depth: np.ndarray) -> Path:
        path = self.maps_path(scene_id, label_version)
        with atomic_write(path, "wb") as stream:
            np.savez(stream, seg_gt=np.ascontiguousarray(seg_gt, dtype=np.uint8),
                     depth=np.ascontiguousarray(depth, dtype=np.float32), key=np.array(key),
                     format=np.array(MAPS_FORMAT))
        return path

    def path(self, scene_id: str) -> Path:
        return self.root / "points" / f"{int(scene_id):06d}.npy"

    def source_record_path(self, scene_id: str) -> Path:
        return self.root / "points" / f"{int(scene_id):06d}.source.json"

    def _record(self, scene_id: str) -> dict | None:
        path = self.source_record_path(scene_id)
        try:
            record = json.loads(path.read_text())
            # checked_ns: records written before it was kept lack it; 0 trusts their stamps, as then
            return {"size": int(record["size"]), "mtime_ns": int(record["mtime_ns"]), "sha1": str(record["sha1"]),
                    "checked_ns": int(record.get("checked_ns", 0))}
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError) as error:
            from .errors import DataError

            raise DataError(f"cached point cloud's source record is corrupt ({error}); delete it or rerun "
                            "`mtc-data cache`", scene_id, path) from error

    def status(self, scene_id: str, source: Path) -> str:
        """Whether the cached cloud of ``scene_id`` still is the depth .mat ``source``: one of
        CURRENT, COPIED, NO_SOURCE (usable), STALE, UNRECORDED, ABSENT (not)."""
        return self._lookup(scene_id, source)[0]

    def _lookup(self, scene_id: str, source: Path) -> tuple[str, dict | None]:
        """(status, the cloud's source record or None)."""
        if not self.path(scene_id).is_file():
            return ABSENT, None
        record = self._record(scene_id)
        checked_ns = time.time_ns()  # before the stat: a later change can only look racier
        try:
            stat = os.stat(source)
        except FileNotFoundError:
            return NO_SOURCE, record
        if record is None:
            return UNRECORDED, None
        stamp = (stat.st_size, stat.st_mtime_ns)
        recorded = stamp == (record["size"], record["mtime_ns"])
        if recorded and record["mtime_ns"] < record["checked_ns"] - RACY_WINDOW_NS:
            return CURRENT, record
        verified = self._verified.get(scene_id)
        if verified is not None and verified[0] == stamp:
            return (CURRENT if recorded else COPIED), record
        if stat.st_size != record["size"] or file_digest(source) != record["sha1"]:
            return STALE, record
        self._verified[scene_id] = stamp, checked_ns
        return (CURRENT if recorded else COPIED), record

    def source_sha1(self, scene_id: str, source: Path) -> str | None:
        """The SHA-1 of the depth .mat the scene's points come from: the cached cloud's record where the
        cloud is usable (no hashing), else a hash of the .mat itself; None when neither is known."""
        status, record = self._lookup(scene_id, source)
        if status in USABLE and record is not None:
            return record["sha1"]
        if source.is_file():
            return file_digest(source)
        return None

    def load(self, scene_id: str, source: Path) -> tuple[np.ndarray, str | None] | None:
        """(the cached cloud of ``scene_id``, the SHA-1 of the .mat it came from or None if unrecorded)
        if the cloud still is the depth .mat ``source``, else None."""
        status, record = self._lookup(scene_id, source)
        if status not in USABLE:
            if status != ABSENT and self.warn_unused:
                self.warn_unused = False  # once per reader: a whole stale cache is one message, not thousands
                log.warning("scene %s: not using the cached point cloud %s, since %s; reading the depth .mat "
                            "instead. Rerun `mtc-data cache` to refresh the cache (`mtc-data check` counts such "
                            "scenes; this is said once)", scene_id, self.path(scene_id), STATUS_REASONS[status])
            return None
        path = self.path(scene_id)
        try:
            return np.load(path, allow_pickle=False), (record["sha1"] if record is not None else None)
        except ARRAY_FILE_ERRORS as error:
            from .errors import DataError

            raise DataError(f"cached point cloud is corrupt ({error}); delete it or rerun `mtc-data cache`",
                            scene_id, path) from error

    def save(self, scene_id: str, source: Path, read_source: Callable[[Path], tuple[np.ndarray, str]]) -> Path:
        """Cache the points of the depth .mat ``source``, with the record of that file.

        ``read_source(source)`` gives (points, SHA-1 of the bytes they were parsed from), from one read
        of the file (:func:`mtc.data.sunrgbd.read_mat_points`), so that the record is the very bytes
        cached. The stat is taken before that read: a change after it moves the mtime, or falls in
        the racy window, and either way the .mat is hashed again before the cloud is used."""
        checked_ns = time.time_ns()
        try:
            stat = os.stat(source)
        except OSError as error:
            from .errors import depth_file_error

            raise depth_file_error(error, scene_id, source) from error
        points, sha1 = read_source(source)
        # Record gone first: a run stopped between the two writes leaves an UNRECORDED cloud, which
        # is not used, never a new cloud under an old record or the reverse.
        self.source_record_path(scene_id).unlink(missing_ok=True)
        path = self.path(scene_id)
        atomic_save_npy(path, np.ascontiguousarray(points, dtype=np.float32))
        self._write_record(scene_id, source, (stat.st_size, stat.st_mtime_ns), sha1, checked_ns)
        return path

    def refresh_record(self, scene_id: str, source: Path) -> None:
        """Re-stamp a COPIED cloud's record with the stamp its .mat was verified at, so that reads stop
        hashing it."""
        if scene_id not in self._verified and self.status(scene_id, source) != COPIED:
            raise ValueError(f"scene {scene_id}: only a cloud whose .mat was verified as copied is re-stamped")
        stamp, checked_ns = self._verified[scene_id]
        self._write_record(scene_id, source, stamp, self._record(scene_id)["sha1"], checked_ns)

    def _write_record(self, scene_id: str, source: Path, stamp: tuple[int, int], sha1: str, checked_ns: int) -> None:
        record = {"source": str(source), "size": stamp[0], "mtime_ns": stamp[1], "sha1": sha1,
                  "checked_ns": checked_ns}
        atomic_write_text(self.source_record_path(scene_id), json.dumps(record))
        self._verified.pop(scene_id, None)

STATUS_REASONS = {
    STALE: "its depth .mat changed since it was cached",
    UNRECORDED: "it does not record its depth .mat (an older mtc wrote it)",
}

"""Write synthetic scenes in the ``sunrgbd_trainval`` layout, atomically per dataset.

Label lines are the exact inverse of the reader's (MMDetection3D's) conversion: a box
``[x, y, z, dx, dy, dz, yaw]`` is written as ``cx cy cz = x y z``, ``c1 c2 c3 = dy/2 dx/2 dz/2``
(half sizes, ``c2`` along the heading) and ``ox oy = cos(yaw) sin(yaw)``. The 2D box is written
1-based like MATLAB's: ``xmin = col0 + 1``, ``w2d = col1 - col0`` for first/last covered
0-based columns ``col0``/``col1`` (rows likewise), so that ``xmin + w2d`` is the last column.

A dataset is written into a hidden temporary sibling of ``OUT`` and renamed into place at the
end, so an interrupted run never leaves a half-written dataset at ``OUT``. The sibling's name holds
the host and process id, so that the next run removes what a killed one left (``kill -9`` runs no
clean-up); a run still alive keeps its own. Without ``overwrite`` the rename itself refuses an
``OUT`` that another process filled in the meantime.

``synth_meta.json`` records ``GENERATOR_VERSION``: it changes whenever the same seed would give other
files, so that data of an older generator is not taken for the current one's.
"""

from __future__ import annotations

import errno
import io
import json
import math
import os
import shutil
import socket
import tempfile
import time
import uuid
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import scipy.io

from ...checks import whole_number
from ..classes import CLASS_NAMES
from ..errors import DataError
from .scene import SynthObject, SynthScene, _check_size, generate_scene, scene_rng

SUBDIRS = ("image", "depth", "calib", "label", "label_v1")
META_FILE = "synth_meta.json"
# 3: validation scenes from their own stream (scene.SPLIT_STREAMS); 2: labelled boxes carry
# LABEL_SLACK (scene.py); 1: everything before (no "version" in the meta file).
GENERATOR_VERSION = 3
# savemat stamps the creation time into the MAT header; a fixed text keeps files byte-identical
# for a given seed. The header's description field is 116 bytes of text (MAT-file v5 format).
_MAT_DESCRIPTION = b"MATLAB 5.0 MAT-file, written by mtc.data.synth"
_MAT_DESCRIPTION_BYTES = 116


def label_line(obj: SynthObject) -> str:
    """``classname xmin ymin w2d h2d cx cy cz c1 c2 c3 ox oy`` for one object."""
    x, y, z, dx, dy, dz, yaw = (float(v) for v in obj.box)
    col0, row0, col1, row1 = (int(round(float(v))) for v in obj.box2d)
    return (f"{obj.classname} {col0 + 1} {row0 + 1} {col1 - col0} {row1 - row0} "
            f"{x:.6f} {y:.6f} {z:.6f} {dy / 2:.6f} {dx / 2:.6f} {dz / 2:.6f} "
            f"{math.cos(yaw):.6f} {math.sin(yaw):.6f}")


def mat_bytes(points: np.ndarray, compress: bool = False) -> bytes:
    """The depth file: ``instance`` = points as N x 6 single, with a time-independent header."""
    buffer = io.BytesIO()
    scipy.io.savemat(buffer, {"instance": np.ascontiguousarray(points, dtype=np.float32)},
                     do_compression=compress)
    data = bytearray(buffer.getvalue())
    if not data.startswith(b"MATLAB 5.0 MAT-file"):
        raise RuntimeError("scipy.io.savemat wrote an unexpected header; cannot make it deterministic")
    data[:_MAT_DESCRIPTION_BYTES] = _MAT_DESCRIPTION.ljust(_MAT_DESCRIPTION_BYTES, b" ")
    return bytes(data)


def write_scene(root: Path, scene_id: int, scene: SynthScene, compress: bool = False) -> None:
    """Write one scene's five files under ``root`` (whose subfolders must exist)."""
    name = f"{scene_id:06d}"
    (root / "image" / f"{name}.jpg").write_bytes(scene.jpeg)
    (root / "depth" / f"{name}.mat").write_bytes(mat_bytes(scene.points, compress))
    (root / "calib" / f"{name}.txt").write_text(scene.calib.to_text())
    labels = "".join(label_line(obj) + "\n" for obj in scene.objects)
    (root / "label" / f"{name}.txt").write_text(labels)
    (root / "label_v1" / f"{name}.txt").write_text(labels)


def _scene_stats(scene: SynthScene) -> dict:
    return {"points": len(scene.points), "names": [obj.classname for obj in scene.objects]}


def _make_and_write(job: tuple[str, int, str, int, int, int, int, bool]) -> dict:
    root, seed, split, index, scene_id, height, width, compress = job
    scene = generate_scene(scene_rng(seed, index, split), height, width)
    write_scene(Path(root), scene_id, scene, compress)
    return _scene_stats(scene)


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core; the geometry calls are tiny


def _prepare_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out}: folder exists and is not empty; pass overwrite=True "
                              "(--overwrite) to replace it")


def _move_into_place(temporary: Path, out: Path, overwrite: bool) -> None:
    if overwrite and out.is_dir() and any(out.iterdir()):
        old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(out, old)
        os.rename(temporary, out)
        shutil.rmtree(old, ignore_errors=True)
        return
    try:  # onto nothing or an empty folder; a folder filled since _prepare_out fails here, atomically
        os.rename(temporary, out)
    except OSError as error:
        if error.errno not in (errno.ENOTEMPTY, errno.EEXIST):
            raise
        raise FileExistsError(f"{out}: another process wrote a dataset there while this one was being "
                              "generated; pass overwrite=True (--overwrite) to replace it") from error


def _temporary_prefix(out: Path) -> str:
    return f".{out.name}.tmp-{socket.gethostname()}-"


def _remove_stale_temporaries(out: Path) -> None:
    """Remove the temporary siblings of ``out`` that killed runs of this host left behind."""
    prefix = _temporary_prefix(out)
    for candidate in out.parent.iterdir():
        pid = candidate.name[len(prefix):].split("-", 1)[0]
        if not candidate.name.startswith(prefix) or not pid.isdigit() or not candidate.is_dir():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(candidate, ignore_errors=True)
        except PermissionError:
            pass  # alive, another user's


def generate_dataset(out_dir: str | Path, num_train: int, num_val: int, seed: int, height: int = 240,
                     width: int = 320, num_workers: int = 1, overwrite: bool = False,
                     compress: bool = False) -> dict:
    """Write ``num_train + num_val`` synthetic scenes to ``out_dir`` in the ``sunrgbd_trainval`` layout.

    Scene ids are 1..num_train (train) then num_train+1..num_train+num_val (val). Training scene
    ``i`` is ``generate_scene(scene_rng(seed, i))`` and validation scene ``num_train + j`` is
    ``generate_scene(scene_rng(seed, j, "val"))``, so the validation split does not depend on
    ``num_train``, and no file depends on ``num_workers``. ``compress`` zlib-compresses the depth
    files (MATLAB -v7 style: about half the size, slower to write). Refuses a non-empty existing
    ``out_dir`` unless ``overwrite``.
    Also writes ``synth_meta.json`` (the parameters and object counts). Returns a summary dict.
    """
    # An empty split file is refused by the reader, and training validates on the val split.
    num_train = whole_number(num_train, "num_train", 1)
    num_val = whole_number(num_val, "num_val", 1)
    seed = whole_number(seed, "seed", 0)
    num_workers = whole_number(num_workers, "num_workers", 1)
    _check_size(height, width)
    # A link is written through: the dataset lands in its target, and the link stays a link.
    out = Path(out_dir).resolve() if Path(out_dir).is_symlink() else Path(out_dir)
    _prepare_out(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(out)

    start = time.perf_counter()
    temporary = Path(tempfile.mkdtemp(prefix=f"{_temporary_prefix(out)}{os.getpid()}-", dir=out.parent))
    try:
        # mkdtemp makes the folder private (0700); the dataset gets a plain mkdir's permissions.
        umask = os.umask(0)
        os.umask(umask)
        temporary.chmod(0o777 & ~umask)
        for sub in SUBDIRS:
            (temporary / sub).mkdir()
        ids = list(range(1, num_train + num_val + 1))
        streams = [("train", i) for i in range(1, num_train + 1)] + [("val", j) for j in range(1, num_val + 1)]
        jobs = [(str(temporary), seed, split, index, scene_id, height, width, compress)
                for (split, index), scene_id in zip(streams, ids)]
        if num_workers == 1:
            stats = [_make_and_write(job) for job in jobs]
        else:
            with ProcessPoolExecutor(max_workers=num_workers, mp_context=get_context("spawn"),
                                     initializer=_init_worker) as pool:
                stats = list(pool.map(_make_and_write, jobs, chunksize=max(1, len(jobs) // (8 * num_workers))))
        (temporary / "train_data_idx.txt").write_text("".join(f"{i}\n" for i in ids[:num_train]))
        (temporary / "val_data_idx.txt").write_text("".join(f"{i}\n" for i in ids[num_train:]))
        names = Counter(name for s in stats for name in s["names"])
        summary = {
            "seed": seed, "num_train": num_train, "num_val": num_val, "height": height, "width": width,
            "objects": sum(names[c] for c in CLASS_NAMES),
            "class_counts": {c: names[c] for c in CLASS_NAMES},
            "distractor_counts": {n: k for n, k in sorted(names.items()) if n not in CLASS_NAMES},
            "mean_points": float(np.mean([s["points"] for s in stats])),
        }
        meta = {"generator": "mtc.data.synth", "version": GENERATOR_VERSION, **summary}
        (temporary / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        _move_into_place(temporary, out, overwrite)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    seconds = time.perf_counter() - start
    return {"out_dir": str(out), **summary, "seconds": round(seconds, 3),
            "scenes_per_second": round(len(ids) / seconds, 2)}


def ensure_dataset(out_dir: str | Path, num_train: int, num_val: int, seed: int, height: int = 240,
                   width: int = 320, num_workers: int = 1) -> str:
    """Make ``out_dir`` hold these synthetic scenes, generating only what is not already there.

    Returns ``"reused"`` (the folder's ``synth_meta.json`` records these settings and this generator
    version), ``"written"`` (nothing there yet; also when another process wrote the same meanwhile)
    or ``"replaced"`` (the same settings of an older generator: the data are mtc's own, derived from
    the settings, and made afresh). Other settings raise ``DataError``: a run would train on other
    scenes than its configuration says. A dataset without ``synth_meta.json`` (the user's own) is
    reused as it is.
    """
    out = Path(out_dir)
    requested = {"version": GENERATOR_VERSION, "seed": seed, "num_train": num_train, "num_val": num_val,
                 "height": height, "width": width}
    arguments = dict(num_train=num_train, num_val=num_val, seed=seed, height=height, width=width,
                     num_workers=num_workers)
    if not (out / "train_data_idx.txt").is_file():
        try:
            generate_dataset(out, **arguments)
            return "written"
        except FileExistsError as error:
            if out.exists() and not out.is_dir():
                raise DataError("is a file, not a folder: no dataset can be written there", path=out) from error
            if not (out / "train_data_idx.txt").is_file():  # not a dataset: the folder holds something else
                raise DataError("this folder is not empty and holds no dataset (no train_data_idx.txt), so no "
                                "synthetic scenes are written over what it holds: give a dataset's folder, or "
                                "a new or empty one (mtc-train: data.root=...)", path=out) from error
    meta_path = out / META_FILE
    if not meta_path.is_file():
        return "reused"
    try:
        meta = json.loads(meta_path.read_text())
        found = {key: meta.get(key, 1 if key == "version" else None) for key in requested}
    except (OSError, ValueError, AttributeError) as error:
        raise DataError(f"cannot read the synthetic dataset's record ({error}); delete the folder to "
                        "synthesise it afresh", path=meta_path) from error
    if found == requested:
        return "reused"
    if {**found, "version": GENERATOR_VERSION} == requested:
        generate_dataset(out, **arguments, overwrite=True)
        return "replaced"
    differences = ", ".join(f"{key} {found[key]} (asked: {value})" for key, value in requested.items()
                            if found[key] != value)
    raise DataError(f"this folder holds synthetic data of other settings: {differences}. Give these settings "
                    "another folder (data.root), or delete it to synthesise it afresh", path=out)


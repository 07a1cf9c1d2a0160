"""``mtc-data convert``: the official SUN RGB-D release -> the ``sunrgbd_trainval`` layout, in Python.

A port of VoteNet's MATLAB extraction (``sunrgbd/matlab/extract_split.m``, ``extract_rgbd_data_v2.m``,
``extract_rgbd_data_v1.m``; MMDetection3D ships the same files in ``data/sunrgbd/matlab/``) and of the
SUNRGBDtoolbox functions they call (``readData/read3dPoints.m``, ``readData/read_3d_pts_general.m``),
so that no MATLAB is needed. The metadata half (paths, label lines, split) is
:mod:`mtc.data.official_meta`; this module converts the scenes. For scene ``imageId`` (1-based index
into the metadata) it writes, under ``OUT``::

    depth/%06d.mat     key ``instance``: N x 6 float32, upright xyz (metres) + RGB in [0, 1]
    image/%06d.jpg     the scene's RGB file, copied byte for byte (``copyfile``)
    calib/%06d.txt     ``Rtilt(:)'`` then ``K(:)'``: column-major, ``dlmwrite``'s 5 significant digits
    label/%06d.txt     v2 label lines;  label_v1/%06d.txt: v1 label lines
    train_data_idx.txt, val_data_idx.txt   imageIds of each split, ``'%d\\n'``, written last

The points (``read3dPoints.m`` + ``read_3d_pts_general.m``, then ``extract_rgbd_data_v2.m``):

1. ``depthVis = imread(depthpath)`` (16-bit PNG); ``bitor(bitshift(d, -3), bitshift(d, 16 - 3))``:
   the 16 bits rotated right by 3 (the sensors store millimetres shifted left by 3);
   ``single(.) / 1000`` metres; ``depth(depth > 8) = 8``: depths beyond 8 m are *clamped* to 8 m,
   not dropped.
2. Back-projection with K on MATLAB's 1-based pixel grid ``[x, y] = meshgrid(1:W, 1:H)``:
   ``x3 = (x - cx) d / fx``, ``y3 = (y - cy) d / fy``, tilted point ``[x3, d, -y3]``; pixels with
   ``d == 0`` are invalid (NaN, then removed).
3. ``points3d = (Rtilt * points3d')'``: upright coordinates. RGB is ``im2double(imread(rgbpath))``,
   the same pixel's colour / 255.
4. Points are in MATLAB's ``(:)`` order -- column by column, top to bottom -- without the invalid
   pixels; ``[points3d, rgb]`` is single precision (single x double is single in MATLAB). We compute
   in double and round once to float32, so values agree with MATLAB's to float32 rounding.

Deliberate differences: MATLAB's ``try ... catch end`` skips a scene silently (and may leave a half
label file); here a missing, corrupt or inconsistent scene stops the conversion with a
:class:`DataError` naming the scene and the file. Every file is written atomically
(:mod:`mtc.io`), so an interrupted conversion leaves no half-written file; a rerun skips the scenes
whose five files all exist (``force`` redoes them). Scenes are independent: ``workers`` processes.
"""

from __future__ import annotations

import os
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import scipy.io

from ..io import atomic_write, atomic_write_bytes, atomic_write_text
from .errors import DataError
from .official_meta import SceneRecord, load_release

MAX_DEPTH_M = 8.0          # read3dPoints.m: depthInpaint(depthInpaint > 8) = 8
DEPTH_BITS_ROTATION = 3    # read3dPoints.m: bitshift(depthVis, -3) | bitshift(depthVis, 16 - 3)
CALIB_FORMAT = "{:.5g}"    # dlmwrite's default precision: 5 significant digits
OUTPUT_FOLDERS = ("depth", "image", "calib", "label", "label_v1")


def decode_depth(raw: np.ndarray) -> np.ndarray:
    """A SUN RGB-D depth PNG (uint16) -> metres (float32, MATLAB's single), clamped at 8 m; 0 = no depth."""
    raw = raw.astype(np.uint16, copy=False)
    millimetres = (raw >> DEPTH_BITS_ROTATION) | (raw << (16 - DEPTH_BITS_ROTATION))  # uint16: bits wrap
    metres = millimetres.astype(np.float32) / np.float32(1000)
    metres[metres > MAX_DEPTH_M] = MAX_DEPTH_M
    return metres


def depth_to_points(depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, Rtilt: np.ndarray) -> np.ndarray:
    """(H, W) metres + (H, W, 3) uint8 RGB -> (N, 6) float32 upright points + colours, MATLAB's order."""
    # MATLAB's (:) runs down each column: the row-major order of the transposed image.
    cols, rows = np.nonzero(depth.T)
    d = depth[rows, cols].astype(np.float64)
    cx, cy, fx, fy = K[0, 2], K[1, 2], K[0, 0], K[1, 1]
    x3 = (cols + 1 - cx) * d / fx      # 1-based pixel coordinates, as meshgrid(1:W, 1:H)
    y3 = (rows + 1 - cy) * d / fy
    tilted = np.stack([x3, d, -y3], axis=1)
    points = np.empty((len(d), 6), dtype=np.float32)
    points[:, :3] = tilted @ np.asarray(Rtilt, dtype=np.float64).T
    points[:, 3:] = rgb[rows, cols] / 255.0
    return points


def calib_text(Rtilt: np.ndarray, K: np.ndarray) -> str:
    """calib/%06d.txt: ``dlmwrite(f, Rtilt(:)', ' ')`` then K, column-major."""
    def row(matrix: np.ndarray) -> str:
        return " ".join(CALIB_FORMAT.format(v) for v in np.asarray(matrix).ravel(order="F"))

    return f"{row(Rtilt)}\n{row(K)}\n"


@dataclass(frozen=True)
class SceneOutputs:
    """The five files of each scene under ``root``; a scene is converted when all five exist (each is
    written atomically, so an existing file is a whole one)."""

    root: Path

    def paths(self, scene_id: str) -> dict[str, Path]:
        suffix = {"depth": "mat", "image": "jpg"}
        return {folder: self.root / folder / f"{scene_id}.{suffix.get(folder, 'txt')}" for folder in OUTPUT_FOLDERS}

    def complete(self, scene_id: str) -> bool:
        return all(path.is_file() for path in self.paths(scene_id).values())


def read_scene_files(record: SceneRecord) -> tuple[bytes, np.ndarray, np.ndarray]:
    """(the RGB file's bytes, its decoded (H, W, 3) uint8 RGB, the depth in metres), checked."""
    scene = record.scene_id
    for path in (record.rgb_path, record.depth_path):
        if not path.parent.parent.is_dir():
            raise DataError(f"scene folder {path.parent.parent} of {record.sequence_name} is missing "
                            "(is SUNRGBD.zip fully unzipped?)", scene, path)
        if not path.is_file():
            raise DataError("file named by the metadata is missing", scene, path)
    image_bytes = record.rgb_path.read_bytes()
    image = cv2.imdecode(np.frombuffer(image_bytes, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise DataError("image cannot be decoded (corrupt or not an image)", scene, record.rgb_path)
    raw = cv2.imread(str(record.depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DataError("depth PNG cannot be decoded (corrupt or not an image)", scene, record.depth_path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DataError(f"depth must be a 16-bit single-channel PNG, got {raw.dtype} of shape {raw.shape}",
                        scene, record.depth_path)
    if raw.shape != image.shape[:2]:
        raise DataError(f"depth is {raw.shape[1]}x{raw.shape[0]} (WxH) but the image {record.rgb_path} is "
                        f"{image.shape[1]}x{image.shape[0]}", scene, record.depth_path)
    return image_bytes, np.ascontiguousarray(image[:, :, ::-1]), decode_depth(raw)


def convert_scene(record: SceneRecord, out: Path, force: bool = False) -> bool:
    """Write one scene's five files (all read and checked first); False if already converted."""
    outputs = SceneOutputs(Path(out))
    if not force and outputs.complete(record.scene_id):
        return False
    image_bytes, rgb, depth = read_scene_files(record)
    points = depth_to_points(depth, rgb, record.K, record.Rtilt)
    if len(points) == 0:
        raise DataError("depth PNG has no valid pixel", record.scene_id, record.depth_path)
    paths = outputs.paths(record.scene_id)
    with atomic_write(paths["depth"]) as stream:  # MATLAB's save(): a v7 (compressed v5) .mat
        scipy.io.savemat(stream, {"instance": points}, do_compression=True)
    atomic_write_bytes(paths["image"], image_bytes)
    atomic_write_text(paths["calib"], calib_text(record.Rtilt, record.K))
    atomic_write_text(paths["label"], record.label_text)
    atomic_write_text(paths["label_v1"], record.label_v1_text)
    return True


@dataclass
class ConversionSummary:
    converted: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)       # already converted
    train: list[str] = field(default_factory=list)
    val: list[str] = field(default_factory=list)
    unassigned: list[str] = field(default_factory=list)    # in neither list of allsplit.mat
    # scene -> why its label/ (label_v1/) file ends before its last 3D object, as the scripts' do
    labels_ended_early: dict[str, str] = field(default_factory=dict)
    labels_v1_ended_early: dict[str, str] = field(default_factory=dict)


def convert_release(release: str | Path, out: str | Path, workers: int | None = None, force: bool = False,
                    progress=None) -> ConversionSummary:
    """Convert every scene of the release at ``release`` into ``out``; DataError at the first bad scene.

    ``progress(done, total)`` is called after each scene. The split files are written only once
    every scene is converted, so a ``sunrgbd_trainval`` folder with split files is complete.
    """
    out = Path(out)
    records = load_release(release)
    outputs = SceneOutputs(out)
    summary = ConversionSummary()
    todo = [r for r in records if force or not outputs.complete(r.scene_id)]
    converting = {r.scene_id for r in todo}
    summary.skipped = [r.scene_id for r in records if r.scene_id not in converting]
    for folder in OUTPUT_FOLDERS:
        (out / folder).mkdir(parents=True, exist_ok=True)
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    done = 0
    if workers == 1:
        for record in todo:
            convert_scene(record, out, force=True)
            done += 1
            if progress:
                progress(done, len(todo))
    else:
        _convert_in_pool(todo, out, workers, progress)
    summary.converted = [r.scene_id for r in todo]
    for split in ("train", "val"):
        ids = [r.scene_id for r in records if r.split == split]
        atomic_write_text(out / f"{split}_data_idx.txt", "".join(f"{int(i)}\n" for i in ids))
        setattr(summary, split, ids)
    summary.unassigned = [r.scene_id for r in records if r.split is None]
    summary.labels_ended_early = {r.scene_id: r.label_ended_early for r in records if r.label_ended_early}
    summary.labels_v1_ended_early = {r.scene_id: r.label_v1_ended_early for r in records if r.label_v1_ended_early}
    return summary


def _convert_in_pool(records: list[SceneRecord], out: Path, workers: int, progress) -> None:
    """Convert in ``workers`` processes; at the first error cancel what has not started and raise it."""
    pool = ProcessPoolExecutor(workers)
    try:
        pending = {pool.submit(convert_scene, record, out, True) for record in records}
        done = 0
        while pending:
            finished, pending = wait(pending, return_when=FIRST_EXCEPTION)
            for future in finished:
                future.result()  # re-raises a scene's DataError here
                done += 1
                if progress:
                    progress(done, len(records))
    finally:
        # Scenes already running finish their (atomic) writes; queued ones never start.
        pool.shutdown(wait=True, cancel_futures=True)


def run_conversion(release: str | Path, out: str | Path, workers: int | None = None, force: bool = False,
                   console=None) -> int:
    """``mtc-data convert``: convert with a progress bar, print the summary; 0 on success."""
    from rich.console import Console
    from rich.progress import Progress

    console = console or Console()
    console.print(f"reading the metadata of {release} ...")
    with Progress(console=console, transient=True, disable=not console.is_terminal) as bar:
        task = bar.add_task("converting scenes", total=None)
        summary = convert_release(release, out, workers, force,
                                  progress=lambda done, total: bar.update(task, completed=done, total=total))
    console.print(f"{out}: {len(summary.converted)} scenes converted, {len(summary.skipped)} already converted "
                  f"(--force redoes them); split {len(summary.train)} train, {len(summary.val)} val")
    if summary.unassigned:
        console.print(f"[yellow]{len(summary.unassigned)} scenes are in neither list of allsplit.mat[/yellow] "
                      f"(converted, in no split file), e.g. {', '.join(summary.unassigned[:5])}", highlight=False)
    for folder, script, ended in (("label", "extract_rgbd_data_v2.m", summary.labels_ended_early),
                                  ("label_v1", "extract_rgbd_data_v1.m", summary.labels_v1_ended_early)):
        if ended:
            examples = "; ".join(f"{scene} ({why})" for scene, why in list(ended.items())[:3])
            scenes = len(summary.train) + len(summary.val) + len(summary.unassigned)
            console.print(f"{folder}/: {len(ended)} of {scenes} files end before their scene's last 3D object, "
                          f"where {script}'s do (the files every SUN RGB-D benchmark uses), e.g. {examples}",
                          highlight=False)
    console.print(f"next: mtc-data cache {out} && mtc-data check {out}", highlight=False)
    return 0

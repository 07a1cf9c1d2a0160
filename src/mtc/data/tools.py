"""What ``mtc-data cache``, ``check`` and ``preview`` do, as functions (the CLI only parses arguments)."""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..io import ARRAY_FILE_ERRORS
from .cache import ABSENT, COPIED, NO_SOURCE, STALE, STATUS_REASONS, UNRECORDED, USABLE
from .classes import CLASS_NAMES, SEG_BACKGROUND, SEG_IGNORE
from .errors import DataError
from .painter_cache import PainterCache
from .sunrgbd import SPLITS, SUNRGBDReader


def _all_scene_ids(reader: SUNRGBDReader) -> tuple[list[str], dict[str, list[str]]]:
    per_split = {split: reader.scene_ids(split) for split in SPLITS}
    ordered = list(dict.fromkeys(per_split["train"] + per_split["val"]))
    return ordered, per_split


def _workers(requested: int | None, jobs: int) -> int:
    return max(1, min(requested or os.cpu_count() or 1, jobs))


def _map(function, items: list, workers: int):
    if workers == 1:
        return [function(item) for item in items]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(function, items, chunksize=max(1, len(items) // (workers * 8))))


# -- reporting bad scenes -----------------------------------------------------------------------
# A kind of error shared by more scenes than this (a wrong folder, a cache of another dataset) is printed
# once, with the other scenes' ids as ranges: still every bad scene named, in a few lines, not 10k.
GROUP_BAD_SCENES_OVER = 3


def print_bad_scenes(console: Console, errors: list[DataError]) -> None:
    """One line per bad scene; a :attr:`DataError.kind` shared by many scenes once, in full for its
    first scene, then the ids of the others."""
    by_kind: dict[str | int, list[DataError]] = {}
    for number, error in enumerate(errors):  # an error of no scene is a group of its own
        by_kind.setdefault(error.kind if error.scene_id is not None else number, []).append(error)
    for group in by_kind.values():
        shown = group if len(group) <= GROUP_BAD_SCENES_OVER else group[:1]
        for error in shown:
            console.print(f"[red]bad[/red] {error}", highlight=False)
        if len(shown) < len(group):
            others = format_scene_ids([str(error.scene_id) for error in group[1:]])
            console.print(f"[red]bad[/red] {len(group) - 1} more scenes like scene {group[0].scene_id} "
                          f"({group[0].kind}): {others}", highlight=False)


def format_scene_ids(scene_ids: list[str]) -> str:
    """``000001-000250, 000300, 000302`` -- runs of 3 or more consecutive numeric ids as ranges."""
    if not all(scene_id.isdigit() for scene_id in scene_ids):
        return ", ".join(scene_ids)
    ordered = sorted(scene_ids, key=int)
    parts, start = [], 0
    for end in range(1, len(ordered) + 1):
        if end == len(ordered) or int(ordered[end]) != int(ordered[end - 1]) + 1:
            run = ordered[start:end]
            parts.append(f"{run[0]}-{run[-1]}" if len(run) >= 3 else ", ".join(run))
            start = end
    return ", ".join(parts)


# -- cache ----------------------------------------------------------------------------------------
def _usable_points_status(reader: SUNRGBDReader, scene_id: str, depth_path: Path) -> str | None:
    """The cache status of the scene's point cloud when it can be kept (USABLE), else None: absent,
    stale, or a record or .npy that is corrupt -- the reader's errors for those say to rerun
    ``mtc-data cache``, so it must rewrite them rather than trust a record of a broken file."""
    try:
        status = reader.cache.status(scene_id, depth_path)
    except DataError:  # a corrupt source record
        return None
    if status not in USABLE:
        return None
    try:  # the header parses and the data are all there (a truncated file cannot be mapped), unread
        np.load(reader.cache.path(scene_id), mmap_mode="r", allow_pickle=False)
    except ARRAY_FILE_ERRORS:
        return None
    return status


def _has_maps(reader: SUNRGBDReader, scene_id: str, label_version: str, key: str) -> bool:
    """Whether valid 2D maps of exactly these source files are cached (corrupt ones are not)."""
    try:
        return reader.cache.load_maps(scene_id, label_version, key) is not None
    except DataError:
        return False


@dataclass(frozen=True)
class _CacheJob:
    root: Path
    cache_dir: Path | None
    label_version: str
    force: bool

    def __call__(self, scene_id: str) -> tuple[str, DataError | None, bool, bool]:
        """(scene, error or None, whether anything was written, whether a point record was re-stamped)."""
        # --force recomputes from the source files, so the reader must not read the cache back.
        reader = SUNRGBDReader(self.root, self.label_version, self.cache_dir, use_cache=not self.force)
        wrote = restamped = False
        try:
            depth_path = reader.depth_path(scene_id)
            status = None if self.force else _usable_points_status(reader, scene_id, depth_path)
            if status is None:
                reader.cache_points(scene_id)
                wrote = True
            elif status == COPIED:
                reader.cache.refresh_record(scene_id, depth_path)
                restamped = True
            key = reader.maps_key(scene_id)
            # key None: a cloud of unknown origin whose .mat is gone; its maps are computed on each read
            if key is not None and (self.force or not _has_maps(reader, scene_id, self.label_version, key)):
                # Computed: no valid maps are cached; a corrupt file goes first, or the read would raise on it.
                reader.cache.maps_path(scene_id, self.label_version).unlink(missing_ok=True)
                scene = reader.read_scene(scene_id, with_maps=True)
                reader.cache.save_maps(scene_id, self.label_version, key, scene.seg_gt, scene.depth_image)
                wrote = True
        except DataError as error:
            return scene_id, error, wrote, restamped
        return scene_id, None, wrote, restamped


def cache_dataset(root: Path, cache_dir: Path | None = None, label_version: str = "v2",
                  workers: int | None = None, force: bool = False) -> int:
    """Write the point cache and the 2D maps of every scene of both splits; 1 if any scene failed.

    Without ``force``, a scene is rewritten only where its cache is missing or no longer matches its
    files (a replaced depth .mat or label file); a .mat copied with a new mtime but the same bytes
    only has its record re-stamped."""
    console = Console(stderr=False)
    reader = SUNRGBDReader(root, label_version, cache_dir)
    ids, _ = _all_scene_ids(reader)
    job = _CacheJob(Path(root), cache_dir, label_version, force)
    results = _map(job, ids, _workers(workers, len(ids)))
    failures = [error for _, error, _, _ in results if error]
    # A scene whose points were written before its label failed counts as failed only.
    written = sum(wrote and not error for _, error, wrote, _ in results)
    restamped = sum(restamped and not wrote and not error for _, error, wrote, restamped in results)
    restamped_text = f", {restamped} re-stamped (depth .mat copied, bytes unchanged)" if restamped else ""
    console.print(f"scene cache {reader.cache.root} (labels {label_version}): {written} written{restamped_text}, "
                  f"{len(ids) - written - restamped - len(failures)} already cached, {len(failures)} failed")
    print_bad_scenes(console, failures)
    return 1 if failures else 0


# -- check ----------------------------------------------------------------------------------------
@dataclass
class SceneReport:
    scene_id: str
    error: DataError | None = None
    num_points: int = 0
    image_hw: tuple[int, int] = (0, 0)
    class_counts: Counter = field(default_factory=Counter)
    skipped_names: Counter = field(default_factory=Counter)
    dropped_zero_size: int = 0
    labelled_fraction: float = 0.0   # pixels that are background or a class (not ignore)
    object_fraction: float = 0.0     # pixels of one of the 10 classes
    cached_points: str = ABSENT      # the PointCache status of its cloud (ABSENT with --no-cache)


@dataclass(frozen=True)
class _CheckJob:
    root: Path
    cache_dir: Path | None
    label_version: str
    use_cache: bool
    painter: PainterCache | None = None  # opened once by check_dataset (meta.json read and validated)

    def __call__(self, scene_id: str) -> SceneReport:
        reader = SUNRGBDReader(self.root, self.label_version, self.cache_dir, use_cache=self.use_cache)
        reader.cache.warn_unused = False  # counted in the summary instead
        try:
            cached_points = (reader.cache.status(scene_id, reader.depth_path(scene_id)) if self.use_cache
                             else ABSENT)
            # With its 2D maps, as the dataset reads it: cached ones are read (a corrupt one is bad).
            scene = reader.read_scene(scene_id, with_maps=True)
            mask = scene.seg_gt
            if self.painter is not None:  # what a painted dataset checks: a good scene has its map
                self.painter.read_map(scene_id, (scene.height, scene.width), scene.painter_inputs)
        except DataError as error:
            return SceneReport(scene_id, error=error)
        labelled = mask != SEG_IGNORE
        return SceneReport(
            scene_id,
            num_points=len(scene.points),
            image_hw=(scene.height, scene.width),
            class_counts=Counter(CLASS_NAMES[k] for k in scene.labels.tolist()),
            skipped_names=Counter(scene.skipped_names),
            dropped_zero_size=scene.dropped_zero_size,
            labelled_fraction=float(labelled.mean()),
            object_fraction=float((labelled & (mask != SEG_BACKGROUND)).mean()),
            cached_points=cached_points,
        )


def check_dataset(root: Path, cache_dir: Path | None = None, label_version: str = "v2",
                  workers: int | None = None, use_cache: bool = True, console: Console | None = None,
                  painter_cache_dir: Path | None = None) -> int:
    """Read every scene of both splits as training would; print a summary; 1 if any scene is bad.

    ``painter_cache_dir``: also read every scene's map from that painter cache as a painted
    dataset would (present, readable, of this image); a scene failing that is bad."""
    console = console or Console()
    try:
        reader = SUNRGBDReader(root, label_version, cache_dir, use_cache=use_cache)
        ids, per_split = _all_scene_ids(reader)
        painter = PainterCache(painter_cache_dir) if painter_cache_dir is not None else None
    except DataError as error:
        console.print(f"[red]bad[/red] {error}", highlight=False)
        return 1
    reports = _map(_CheckJob(Path(root), cache_dir, label_version, use_cache, painter), ids,
                   _workers(workers, len(ids)))
    good = [r for r in reports if r.error is None]
    bad = [r for r in reports if r.error is not None]

    try:
        reader.check_splits_disjoint()
        overlap = None
    except DataError as error:
        overlap = error
    table = Table(title=f"SUN RGB-D check: {root} (labels {label_version})", show_header=False)
    table.add_column("what")
    table.add_column("value")
    table.add_row("scenes", f"{len(per_split['train'])} train, {len(per_split['val'])} val, "
                            f"{len(good)} good, {len(bad)} bad")
    if overlap:  # as bad as a bad scene: training refuses the dataset
        table.add_row("[red]in both splits[/red]", escape(overlap.reason))
    cache_root = Path(cache_dir) if cache_dir is not None else Path(root) / "mtc_cache"
    table.add_row("points read from", _points_read_from([r.cached_points for r in good], cache_root, use_cache))
    if painter is not None:
        source = f", from {painter.meta['source']}" if painter.meta.get("source") else ""
        table.add_row("painter maps", f"{painter.root} ({painter.num_channels} channels{source}): "
                                      f"{len(good)} of {len(ids)} scenes read and match their image")
    if good:
        points = np.array([r.num_points for r in good])
        sizes = Counter(r.image_hw for r in good)
        table.add_row("points per scene", f"min {points.min():,}, median {int(np.median(points)):,}, "
                                          f"max {points.max():,}")
        table.add_row("image sizes (HxW)", ", ".join(f"{h}x{w}: {n}" for (h, w), n in sizes.most_common(5)))
        classes = sum((r.class_counts for r in good), Counter())
        table.add_row("objects of the 10 classes",
                      f"{sum(classes.values())}: " + ", ".join(f"{name} {classes[name]}" for name in CLASS_NAMES))
        skipped = sum((r.skipped_names for r in good), Counter())
        table.add_row("skipped other names", f"{sum(skipped.values())}"
                      + (": " + ", ".join(f"{k} {v}" for k, v in skipped.most_common(8)) if skipped else ""))
        table.add_row("zero-size boxes dropped", str(sum(r.dropped_zero_size for r in good)))
        table.add_row("2D GT: labelled / object pixels",
                      f"{np.mean([r.labelled_fraction for r in good]):.1%} / "
                      f"{np.mean([r.object_fraction for r in good]):.1%} (mean over scenes)")
    console.print(table)
    print_bad_scenes(console, [report.error for report in bad])
    return 1 if bad or overlap else 0


def _points_read_from(statuses: list[str], cache_root: Path, use_cache: bool) -> str:
    """Where the good scenes' points came from: the cache (and how current it is) or the .mat files."""
    if not use_cache:
        return "the depth .mat files (--no-cache)"
    counts = Counter(statuses)
    from_cache = sum(counts[status] for status in USABLE)
    parts = [f"the cache {cache_root}: {from_cache} scenes"] if from_cache else []
    if counts[COPIED]:
        parts[-1] += f" ({counts[COPIED]} whose .mat has a new mtime but the same bytes)"
    if counts[NO_SOURCE]:
        parts[-1] += f" ({counts[NO_SOURCE]} whose .mat is gone)"
    from_mat = len(statuses) - from_cache
    if from_mat:
        text = f"the depth .mat: {from_mat} scenes"
        unused = [f"{counts[status]} {status}: {STATUS_REASONS[status]}" for status in (STALE, UNRECORDED)
                  if counts[status]]
        if unused:  # training reads these from the .mat too: correct, but the cache buys nothing there
            text = f"[yellow]{text} whose cache is out of date ({'; '.join(unused)}): rerun `mtc-data cache`[/yellow]"
        parts.append(text)
    return "; ".join(parts) if parts else "nothing (no good scene)"


# -- preview --------------------------------------------------------------------------------------
def preview_scene(root: Path, scene_id: str, out: Path, cache_dir: Path | None = None,
                  label_version: str = "v2") -> int:
    from ..viz.draw import save_png
    from ..viz.preview import render_scene_preview

    scene = SUNRGBDReader(root, label_version, cache_dir).read_scene(scene_id)
    save_png(out, render_scene_preview(scene))
    print(f"wrote {out}")
    return 0

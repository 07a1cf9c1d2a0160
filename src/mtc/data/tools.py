"""What ``mtc-data cache``, ``check`` and ``preview`` do, as functions (the CLI only parses arguments)."""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from .classes import CLASS_NAMES, SEG_BACKGROUND, SEG_IGNORE
from .errors import DataError
from .seg_gt import seg_gt_from_boxes
from .sunrgbd import SPLITS, SUNRGBDReader, load_mat_points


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


# -- cache ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _CacheJob:
    root: Path
    cache_dir: Path | None
    label_version: str
    force: bool

    def __call__(self, scene_id: str) -> tuple[str, str | None, bool]:
        """(scene, error or None, whether anything was written)."""
        # --force recomputes from the source files, so the reader must not read the cache back.
        reader = SUNRGBDReader(self.root, self.label_version, self.cache_dir, use_cache=not self.force)
        wrote = False
        try:
            if self.force or not reader.cache.path(scene_id).is_file():
                reader.cache.save(scene_id, load_mat_points(reader.depth_path(scene_id), scene_id))
                wrote = True
            digest = reader.read_labels(scene_id).digest
            if self.force or reader.cache.load_maps(scene_id, self.label_version, digest) is None:
                scene = reader.read_scene(scene_id, with_maps=True)  # computed: no valid maps cached
                reader.cache.save_maps(scene_id, self.label_version, digest, scene.seg_gt, scene.depth_image)
                wrote = True
        except DataError as error:
            return scene_id, str(error), wrote
        return scene_id, None, wrote


def cache_dataset(root: Path, cache_dir: Path | None = None, label_version: str = "v2",
                  workers: int | None = None, force: bool = False) -> int:
    """Write the point cache and the 2D maps of every scene of both splits; 1 if any scene failed."""
    console = Console(stderr=False)
    reader = SUNRGBDReader(root, label_version, cache_dir)
    ids, _ = _all_scene_ids(reader)
    job = _CacheJob(Path(root), cache_dir, label_version, force)
    results = _map(job, ids, _workers(workers, len(ids)))
    written = sum(1 for _, error, wrote in results if wrote)
    failures = [error for _, error, _ in results if error]
    console.print(f"scene cache {reader.cache.root} (labels {label_version}): {written} written, "
                  f"{len(ids) - written - len(failures)} already cached, {len(failures)} failed")
    for error in failures:
        console.print(f"[red]bad[/red] {error}", highlight=False)
    return 1 if failures else 0


# -- check ----------------------------------------------------------------------------------------
@dataclass
class SceneReport:
    scene_id: str
    error: str | None = None
    num_points: int = 0
    image_hw: tuple[int, int] = (0, 0)
    class_counts: Counter = field(default_factory=Counter)
    skipped_names: Counter = field(default_factory=Counter)
    dropped_zero_size: int = 0
    labelled_fraction: float = 0.0   # pixels that are background or a class (not ignore)
    object_fraction: float = 0.0     # pixels of one of the 10 classes


@dataclass(frozen=True)
class _CheckJob:
    root: Path
    cache_dir: Path | None
    label_version: str
    use_cache: bool

    def __call__(self, scene_id: str) -> SceneReport:
        reader = SUNRGBDReader(self.root, self.label_version, self.cache_dir, use_cache=self.use_cache)
        try:
            scene = reader.read_scene(scene_id)
            mask = seg_gt_from_boxes(scene.points, scene.pixels, scene.boxes, scene.labels,
                                     scene.height, scene.width)
        except DataError as error:
            return SceneReport(scene_id, error=str(error))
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
        )


def check_dataset(root: Path, cache_dir: Path | None = None, label_version: str = "v2",
                  workers: int | None = None, use_cache: bool = True, console: Console | None = None) -> int:
    """Read every scene of both splits as training would; print a summary; 1 if any scene is bad."""
    console = console or Console()
    try:
        reader = SUNRGBDReader(root, label_version, cache_dir, use_cache=use_cache)
        ids, per_split = _all_scene_ids(reader)
    except DataError as error:
        console.print(f"[red]bad[/red] {error}", highlight=False)
        return 1
    reports = _map(_CheckJob(Path(root), cache_dir, label_version, use_cache), ids, _workers(workers, len(ids)))
    good = [r for r in reports if r.error is None]
    bad = [r for r in reports if r.error is not None]

    overlap = set(per_split["train"]) & set(per_split["val"])
    table = Table(title=f"SUN RGB-D check: {root} (labels {label_version})", show_header=False)
    table.add_column("what")
    table.add_column("value")
    table.add_row("scenes", f"{len(per_split['train'])} train, {len(per_split['val'])} val, "
                            f"{len(good)} good, {len(bad)} bad")
    if overlap:
        table.add_row("[yellow]in both splits[/yellow]", f"{len(overlap)} scenes, e.g. {sorted(overlap)[:3]}")
    cache_root = Path(cache_dir) if cache_dir is not None else Path(root) / "mtc_cache"
    # A cached scene is checked as training reads it, from the cache: a depth .mat replaced since is not read.
    table.add_row("points read from", f"the cache {cache_root} where it has a scene (--no-cache: every depth .mat)"
                  if use_cache and (cache_root / "points").is_dir() else "the depth .mat files")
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
    for report in bad:
        console.print(f"[red]bad[/red] {report.error}", highlight=False)
    return 1 if bad else 0


# -- preview --------------------------------------------------------------------------------------
def preview_scene(root: Path, scene_id: str, out: Path, cache_dir: Path | None = None,
                  label_version: str = "v2") -> int:
    from ..viz.draw import save_png
    from ..viz.preview import render_scene_preview

    scene = SUNRGBDReader(root, label_version, cache_dir).read_scene(scene_id)
    save_png(out, render_scene_preview(scene))
    print(f"wrote {out}")
    return 0

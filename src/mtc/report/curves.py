"""Training curves from the CSVLogger's files and precision-recall curves of an evaluation.

Training curves: ``<job>/csv/version_*/metrics.csv`` (Lightning's CSVLogger). A resumed run starts
a new version; versions are read in order and a later version's value for an epoch replaces an
earlier one's. Per epoch a metric is the mean of its logged values in that epoch (epoch-level
``*_epoch`` columns are used instead of ``*_step`` ones). The metrics drawn are the losses and the
headline figures (``loss``, ``grad_norm``, ``mAP``, ``AP@t``, ``mIoU`` as the last part of the name),
not the per-class ones.

PR curves: ``pr_curves.npz`` holds, for IoU 0.25 and 0.5 (those evaluated), ``recall@<t>/<class>``
and ``precision@<t>/<class>`` along the ranked detections, ``scores/<class>``, plus
``class_names``, ``iou_thresholds`` and the evaluation ``seed``; ``pr_curves.png`` draws them, one
panel per class.
"""

from __future__ import annotations

import csv
import io
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..evaluation.detection import PRCurve, threshold_key, voc_ap
from ..io import ARRAY_FILE_ERRORS, atomic_write_bytes
from ..viz.draw import save_png
from .charts import Series, grid, line_chart

__all__ = ["CURVE_IOU_THRESHOLDS", "read_training_curves", "write_training_curves", "save_pr_curves",
           "load_pr_curves", "draw_pr_curves"]

CURVE_IOU_THRESHOLDS: tuple[float, ...] = (0.25, 0.5)
_PLOTTED = re.compile(r"^(train|val)/(.+/)?(loss|grad_norm|mAP|mIoU|AP@[0-9.]+)$")


def _version_number(path: Path) -> int:
    suffix = path.parent.name.rpartition("_")[2]
    return int(suffix) if suffix.isdigit() else -1


def read_training_curves(job_path: Path) -> dict[str, dict[int, float]]:
    """``{metric: {epoch: value}}`` of a job's CSV logs ({} when it has none). Unreadable or
    malformed files raise ValueError naming the file."""
    curves: dict[str, dict[int, float]] = {}
    for path in sorted(Path(job_path).glob("csv/version_*/metrics.csv"), key=_version_number):
        sums: dict[str, dict[int, list[float]]] = {}
        try:
            with path.open(newline="", encoding="utf-8") as stream:
                for line in csv.DictReader(stream):
                    if not line.get("epoch"):
                        continue
                    epoch = int(float(line["epoch"]))
                    for column, text in line.items():
                        if not text or column in ("epoch", "step") or column is None or column.endswith("_step"):
                            continue
                        name = column[: -len("_epoch")] if column.endswith("_epoch") else column
                        if _PLOTTED.match(name):
                            sums.setdefault(name, {}).setdefault(epoch, []).append(float(text))
        except (OSError, UnicodeDecodeError, csv.Error, ValueError) as error:
            raise ValueError(f"{path}: cannot read the training log ({error})") from None
        for name, by_epoch in sums.items():
            curves.setdefault(name, {}).update({epoch: float(np.mean(v)) for epoch, v in by_epoch.items()})
    return curves


def _file_name(metric: str) -> str:
    return "curves_" + re.sub(r"[^A-Za-z0-9@.+-]+", "_", metric).strip("_") + ".png"


def write_training_curves(settings: Mapping[str, Mapping[str, Mapping[str, dict[int, float]]]],
                          folder: Path) -> list[Path]:
    """One ``curves_<metric>.png`` per metric: a panel per setting, a line per job.

    ``settings``: ``{setting label: {job name: {metric: {epoch: value}}}}``."""
    metrics = sorted({m for jobs in settings.values() for curves in jobs.values() for m in curves})
    written = []
    for metric in metrics:
        panels = []
        for label, jobs in settings.items():
            series = [Series(f"job {job}", sorted(curves[metric]), [curves[metric][e] for e in sorted(curves[metric])])
                      for job, curves in jobs.items() if metric in curves]
            if series:
                name = metric.rpartition("/")[2]
                # A gradient norm falls by orders of magnitude in the first epochs (1,800 to 20 for the
                # Proposer of the CPU recipe): on a linear axis every later epoch is a flat line at 0.
                panels.append(line_chart(series, label, "epoch", name, integer_x=True, log_y=name == "grad_norm"))
        if panels:
            figure = grid(panels, columns=min(len(panels), 3))
            written.append(save_png(Path(folder) / _file_name(metric), figure))
    return written


def save_pr_curves(path: Path, curves: Mapping[tuple[str, str], PRCurve], class_names: Sequence[str],
                   seed=None, thresholds: Sequence[float] = CURVE_IOU_THRESHOLDS) -> Path | None:
    """Write the curves at ``thresholds`` (those present) to ``path`` (.npz, atomic); None if none."""
    keys = [threshold_key(t) for t in thresholds if any(k == threshold_key(t) for k, _ in curves)]
    if not keys:
        return None
    arrays: dict[str, np.ndarray] = {"class_names": np.array(list(class_names)), "iou_thresholds": np.array(keys),
                                     "seed": np.array(-1 if seed is None else seed)}
    for (key, name), curve in curves.items():
        if key in keys:
            arrays[f"recall@{key}/{name}"] = curve.recall
            arrays[f"precision@{key}/{name}"] = curve.precision
            arrays[f"scores/{name}"] = curve.scores
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def load_pr_curves(path: Path) -> dict[tuple[str, str], PRCurve]:
    """``{(threshold key, class): PRCurve}`` back from :func:`save_pr_curves`'s file."""
    try:
        with np.load(path, allow_pickle=False) as data:
            curves = {}
            for key in data["iou_thresholds"].tolist():
                for name in data["class_names"].tolist():
                    if f"recall@{key}/{name}" in data:
                        curves[(key, name)] = PRCurve(data[f"scores/{name}"], data[f"recall@{key}/{name}"],
                                                      data[f"precision@{key}/{name}"])
            return curves
    except ARRAY_FILE_ERRORS as error:
        raise ValueError(f"{path}: not a pr_curves.npz file ({error})") from None


def draw_pr_curves(curves: Mapping[tuple[str, str], PRCurve], class_names: Sequence[str],
                   path: Path, title: str = "", thresholds: Sequence[float] = CURVE_IOU_THRESHOLDS) -> Path | None:
    """``path`` (PNG): per class a panel with a precision-recall line per IoU threshold of
    ``thresholds`` (AP in the legend); classes without ground truth are left out. None when there is
    nothing to draw."""
    wanted = {threshold_key(t) for t in thresholds}
    keys = sorted({key for key, _ in curves if key in wanted})
    panels = []
    for name in class_names:
        series = []
        for key in keys:
            curve = curves.get((key, name))
            if curve is None:
                continue
            ap = voc_ap(curve.recall, curve.precision) if curve.recall.size else 0.0
            series.append(Series(f"IoU {key}: AP {100 * ap:.1f}", curve.recall, curve.precision))
        if series:
            panels.append(line_chart(series, f"{title} {name}".strip(), "recall", "precision",
                                     x_range=(0.0, 1.0), y_range=(0.0, 1.02), size=(300, 360)))
    if not panels:
        return None
    return save_png(path, grid(panels, columns=min(len(panels), 5)))

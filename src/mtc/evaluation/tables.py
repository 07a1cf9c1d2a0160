"""Result tables in the layout of the paper's per-category Tables 9-12, for people to read.

Columns are the 10 classes in the paper's (alphabetical) order -- bathtub, bed, bookshelf, chair,
desk, dresser, night_stand, sofa, table, toilet -- then the overall figure; rows are either
metrics of one model (:func:`metrics_table`: AP@0.25, AP@0.50, AP@0.75, mAP) or methods at one
metric (:func:`methods_table`, :func:`paper_tables`: one table per metric, like Tables 9-12).
Values are shown in percent with one decimal like the paper; a missing or undefined value
(e.g. a class without ground truth) shows as "-".

A result may be a :class:`~mtc.evaluation.detection.DetectionResult`, a
:class:`~mtc.evaluation.repeated.RepeatedResult` (cells show ``mean ± std``) or a flat
``{key: value}`` dict with :meth:`DetectionResult.to_flat_dict` keys. Tables print to the
terminal with rich and are written as markdown or JSON atomically (temporary file, then
``os.replace``), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence, Union

from ..io import atomic_write_text
from .detection import MAP_IOU_THRESHOLDS, PAPER_IOU_THRESHOLDS, DetectionResult, threshold_key
from .repeated import RepeatedResult

__all__ = ["PAPER_CLASS_ORDER", "PAPER_CLASS_HEADERS", "Cell", "ResultTable", "metrics_table",
           "methods_table", "paper_tables", "default_metrics", "atomic_write_text"]

PAPER_CLASS_ORDER: tuple[str, ...] = (
    "bathtub", "bed", "bookshelf", "chair", "desk", "dresser", "night_stand", "sofa", "table", "toilet",
)
PAPER_CLASS_HEADERS: dict[str, str] = {
    "bathtub": "Bathtub", "bed": "Bed", "bookshelf": "Bookshelf", "chair": "Chair", "desk": "Desk",
    "dresser": "Dresser", "night_stand": "Nightstand", "sofa": "Sofa", "table": "Table", "toilet": "Toilet",
}
MAP_LABEL = "mAP (AP.25:.95)"

Result = Union[DetectionResult, RepeatedResult, Mapping[str, float]]


@dataclass(frozen=True)
class Cell:
    """One value (a fraction, e.g. 0.641) and its standard deviation over runs, if any."""

    mean: float
    std: float | None = None

    def format(self, scale: float, decimals: int) -> str:
        if self.mean is None or math.isnan(self.mean):
            return "-"
        text = f"{self.mean * scale:.{decimals}f}"
        if self.std is not None and not math.isnan(self.std):
            text += f" ± {self.std * scale:.{decimals}f}"
        return text


@dataclass(frozen=True)
class ResultTable:
    """A table of cells: ``cells[r][c]`` is row ``rows[r]``, column ``columns[c]``."""

    title: str
    row_header: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    cells: tuple[tuple[Cell, ...], ...]
    scale: float = 100.0
    decimals: int = 1

    def formatted(self) -> list[list[str]]:
        return [[cell.format(self.scale, self.decimals) for cell in row] for row in self.cells]

    def to_markdown(self) -> str:
        header = [self.row_header, *self.columns]
        lines = [f"**{self.title}**", "", "| " + " | ".join(header) + " |",
                 "|" + "|".join([":---"] + ["---:"] * len(self.columns)) + "|"]
        for name, row in zip(self.rows, self.formatted()):
            lines.append("| " + " | ".join([name, *row]) + " |")
        return "\n".join(lines) + "\n"

    def to_json_dict(self) -> dict:
        """Raw fractions (not percent); NaN becomes null so that the file is strict JSON."""
        def number(value):
            return None if value is None or math.isnan(value) else float(value)

        return {
            "title": self.title, "row_header": self.row_header, "columns": list(self.columns),
            "rows": [{"name": name, "values": {column: {"mean": number(cell.mean), "std": number(cell.std)}
                                               for column, cell in zip(self.columns, row)}}
                     for name, row in zip(self.rows, self.cells)],
        }

    def to_rich(self):
        from rich.table import Table

        table = Table(title=self.title)
        table.add_column(self.row_header, justify="left", style="bold")
        for column in self.columns:
            table.add_column(column, justify="right")
        for name, row in zip(self.rows, self.formatted()):
            table.add_row(name, *row)
        return table

    def print(self, console=None) -> None:
        """Print to the terminal with rich (``console``: a ``rich.console.Console``; by default a
        new one at least as wide as the table, so that no cell is cut)."""
        if console is None:
            from rich.console import Console

            text = [[self.row_header, *self.columns]]
            text += [[name, *row] for name, row in zip(self.rows, self.formatted())]
            needed = sum(max(len(line[i]) for line in text) + 3 for i in range(len(text[0]))) + 1
            console = Console()
            console = Console(width=max(console.width, needed, len(self.title)))
        console.print(self.to_rich())

    def write_markdown(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, self.to_markdown())

    def write_json(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, json.dumps(self.to_json_dict(), indent=2, allow_nan=False) + "\n")


# ----------------------------------------------------------------------------------------------


def _values(result: Result) -> tuple[Mapping[str, float], Mapping[str, float] | None]:
    """(means, stds or None) under the flat keys of :meth:`DetectionResult.to_flat_dict`."""
    if isinstance(result, DetectionResult):
        return result.to_flat_dict(), None
    if isinstance(result, RepeatedResult):
        return result.mean, result.std
    if isinstance(result, Mapping):
        return result, None
    raise ValueError(f"a table needs a DetectionResult, a RepeatedResult or a dict of metrics, "
                     f"got {type(result).__name__}")


def _cell(means: Mapping[str, float], stds: Mapping[str, float] | None, key: str) -> Cell:
    mean = means.get(key, float("nan"))
    std = None if stds is None else stds.get(key)
    return Cell(float(mean), None if std is None else float(std))


def _metric_keys(metric: str) -> tuple[str, str]:
    """(per-class key prefix, overall key) of a metric named "mAP" or "AP@<t>" (t a float or str)."""
    if metric == "mAP":
        return "mAP", "mAP"
    if metric.startswith("AP@"):
        key = f"AP@{threshold_key(float(metric[3:]))}"
        return key, key
    raise ValueError(f"unknown table metric {metric!r}: use 'mAP' or 'AP@0.25'-style names")


def _metric_label(metric: str, thresholds: Sequence[float] = MAP_IOU_THRESHOLDS) -> str:
    """A row's name; the mAP's says which thresholds it averages (``thresholds``: those evaluated)."""
    if metric != "mAP":
        return _metric_keys(metric)[1]
    if _is_paper_map(thresholds):
        return MAP_LABEL
    return f"mAP (AP@{', '.join(threshold_key(t) for t in thresholds)})"


def _is_paper_map(thresholds: Sequence[float]) -> bool:
    return [threshold_key(t) for t in thresholds] == [threshold_key(t) for t in MAP_IOU_THRESHOLDS]


def _evaluated_thresholds(means: Mapping[str, float]) -> tuple[float, ...]:
    """The IoU thresholds a result has class means at (its ``AP@<t>`` keys), ascending."""
    return tuple(sorted(float(key[3:]) for key in means if key.startswith("AP@") and "/" not in key))


def _row(means, stds, metric: str, classes: Sequence[str]) -> tuple[Cell, ...]:
    prefix, overall = _metric_keys(metric)
    return tuple(_cell(means, stds, f"{prefix}/{name}") for name in classes) + (_cell(means, stds, overall),)


def _columns(classes: Sequence[str], last: str) -> tuple[str, ...]:
    return tuple(PAPER_CLASS_HEADERS.get(name, name) for name in classes) + (last,)


def default_metrics(thresholds: Sequence[float] = PAPER_IOU_THRESHOLDS) -> tuple[str, ...]:
    return tuple(f"AP@{threshold_key(t)}" for t in thresholds) + ("mAP",)


def metrics_table(result: Result, metrics: Sequence[str] | None = None, title: str = "3D detection (SUN RGB-D)",
                  classes: Sequence[str] = PAPER_CLASS_ORDER, decimals: int = 1) -> ResultTable:
    """One model: rows AP@0.25, AP@0.50, AP@0.75 and mAP (by default), columns the classes in the
    paper's order and "Overall" (the class mean). A result evaluated at other IoU thresholds than the
    paper's mAP grid (``eval.iou_thresholds``) gets a row per threshold it has, and its mAP row says
    which it averages."""
    means, stds = _values(result)
    thresholds = _evaluated_thresholds(means) or MAP_IOU_THRESHOLDS
    if metrics is None:
        metrics = default_metrics() if _is_paper_map(thresholds) else default_metrics(thresholds)
    metrics = tuple(metrics)
    return ResultTable(title=title, row_header="Metric", rows=tuple(_metric_label(m, thresholds) for m in metrics),
                       columns=_columns(classes, "Overall"),
                       cells=tuple(_row(means, stds, m, classes) for m in metrics), decimals=decimals)


def methods_table(results: Mapping[str, Result], metric: str = "AP@0.25", title: str | None = None,
                  classes: Sequence[str] = PAPER_CLASS_ORDER, decimals: int = 1) -> ResultTable:
    """Several methods at one metric, like one of the paper's Tables 9-12: rows the methods, columns
    the classes in the paper's order and the overall figure (headed by the metric). A mAP column says
    which IoU thresholds it averages, as :func:`metrics_table`'s row does; mAPs over different
    thresholds do not share a column."""
    if not results:
        raise ValueError("methods_table needs at least one method")
    values = {name: _values(result) for name, result in results.items()}
    grids = {name: _evaluated_thresholds(means) or MAP_IOU_THRESHOLDS for name, (means, _) in values.items()}
    if metric == "mAP" and len(set(grids.values())) > 1:
        raise ValueError("methods_table: these mAPs average different IoU thresholds: " + "; ".join(
            f"{name}: {', '.join(threshold_key(t) for t in grid)}" for name, grid in grids.items()))
    label = _metric_label(metric, next(iter(grids.values())))
    rows = [_row(means, stds, metric, classes) for means, stds in values.values()]
    return ResultTable(title=title or f"3D detection on SUN RGB-D: per-category {label}", row_header="Method",
                       rows=tuple(results), columns=_columns(classes, label), cells=tuple(rows), decimals=decimals)


def paper_tables(results: Mapping[str, Result], metrics: Sequence[str] | None = None,
                 decimals: int = 1) -> list[ResultTable]:
    """Tables 9-12 of the paper for these methods: AP@0.25, AP@0.50, AP@0.75 and mAP."""
    metrics = default_metrics() if metrics is None else tuple(metrics)
    return [methods_table(results, metric, decimals=decimals) for metric in metrics]


def segmentation_table(result: Result, rows: Sequence[str], class_names: Sequence[str],
                       title: str = "2D segmentation (generated GT)", decimals: int = 1) -> ResultTable:
    """2D stages and heads as rows (``rows``: metric-key prefixes such as ``"painter/dl3"``), columns the
    labels' IoU (background first) and the mIoU over all labels (the paper's "2D mIoU")."""
    if isinstance(result, DetectionResult):
        raise TypeError("segmentation_table takes segmentation metrics, not a DetectionResult")
    means, stds = (result.mean, result.std) if isinstance(result, RepeatedResult) else (result, None)
    cells = tuple(tuple(_cell(means, stds, f"{row}/IoU/{name}") for name in class_names)
                  + (_cell(means, stds, f"{row}/mIoU"),) for row in rows)
    columns = tuple(PAPER_CLASS_HEADERS.get(name, name.capitalize()) for name in class_names) + ("mIoU",)
    return ResultTable(title=title, row_header="2D stage / head", rows=tuple(row.replace("/", " ") for row in rows),
                       columns=columns, cells=cells, decimals=decimals)

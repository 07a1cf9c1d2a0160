"""The report's table: one row per setting (and variant), the paper's layout and statistics.

Column groups, each with AP@0.25, AP@0.50, AP@0.75 (when evaluated), mAP and each 2D stage's mIoU:

* ``best``  -- the best training, mean ± std over its evaluations (the paper's main number);
* ``all``   -- every evaluation of every training, mean ± std (the paper's number in parentheses);
* ``trainings`` -- the trainings' means, mean ± std: the spread between training seeds (shown when
  a row has two trainings or more);
* ``paper best`` / ``paper``  -- the published numbers of the matched table
  (:mod:`mtc.report.paper`), where it has them; the paper's 2D figure is the last 2D stage's mIoU.

Values are fractions inside the table (shown in percent, like the paper); published percentages are
divided by 100.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

from ..cli.values import override_key
from ..evaluation.tables import Cell, ResultTable
from .paper import DETECTION, MIOU, PaperTable, config_value
from .stats import Row

__all__ = ["row_label", "row_labels", "varied_keys", "metric_columns", "report_table"]


def varied_keys(rows: Sequence[Row]) -> list[str]:
    """Override keys whose value differs between rows (a key some rows lack counts as varied),
    including the keys variants override."""
    keys = sorted({key for row in rows for key in row.setting})
    varied = [key for key in keys if len({row.setting.get(key) for row in rows}) > 1]
    variant_keys = {override_key(item) for row in rows for item in row.variant_overrides}
    return varied + sorted(variant_keys - set(varied))


def row_label(row: Row, shown_keys: Sequence[str]) -> str:
    """``cascade=3d2d3d`` (only the keys that vary across the report; "all jobs" when none does),
    `` · <variant>`` appended."""
    label = " ".join(f"{key}={row.setting[key]}" for key in shown_keys if key in row.setting) or "all jobs"
    return f"{label} · {row.variant}" if row.variant else label


def _preset_label(row: Row) -> str | None:
    """``"<table.row> · <evaluation>"`` of a preset's job (evaluation: the variant or table.base)."""
    name = config_value(row.config, "table.row")
    if name is None:
        return None
    evaluation = row.variant or config_value(row.config, "table.base")
    return f"{name} · {evaluation}" if evaluation is not None and str(evaluation) != str(name) else str(name)


def row_labels(rows: Sequence[Row]) -> list[str]:
    """The rows' names: the presets' table labels when every row has one and they are distinct,
    else the overrides that vary (:func:`row_label`)."""
    presets = [_preset_label(row) for row in rows]
    if None not in presets and len(set(presets)) == len(presets):
        return presets
    shown = varied_keys(rows)
    return [row_label(row, shown) for row in rows]


def metric_columns(rows: Sequence[Row]) -> list[str]:
    """AP@0.25, AP@0.50, AP@0.75, mAP where any row has them, then ``<stage> mIoU`` per 2D stage."""
    columns = [metric for metric in DETECTION if any(metric in row.all.mean for row in rows)]
    stages: list[str] = []
    for row in rows:
        stages += [stage for stage in row.segmentation if stage not in stages]
    return columns + [f"{stage} mIoU" for stage in stages]


def _key(row: Row, column: str) -> str | None:
    if column.endswith(" mIoU"):
        return row.segmentation.get(column[: -len(" mIoU")])
    return column


def _cell(result, key: str | None) -> Cell:
    if key is None or key not in result.mean:
        return Cell(math.nan)
    return Cell(result.mean[key], result.std.get(key))


def _paper_cell(values: Mapping, column: str, which: str) -> Cell:
    value = getattr(values.get(column), which, None) if values else None
    return Cell(math.nan if value is None else value / 100.0)


def report_table(rows: Sequence[Row], paper: PaperTable | None = None, title: str = "sweep") -> ResultTable:
    """The whole report as one :class:`ResultTable` (column names ``"<group> <metric>"``)."""
    if not rows:
        raise ValueError("a report needs at least one completed job")
    metrics = metric_columns(rows)
    columns, cells = [], [[] for _ in rows]
    groups = [("best", lambda row: row.best), ("all", lambda row: row.all)]
    if any(len(row.jobs) > 1 for row in rows):
        groups.append(("trainings", lambda row: row.trainings))
    for group, result_of in groups:
        columns += [f"{group} {metric}" for metric in metrics]
        for index, row in enumerate(rows):
            cells[index] += [_cell(result_of(row), _key(row, metric)) for metric in metrics]
    if paper is not None:
        published = [paper.lookup(row.config, row.variant) for row in rows]
        for which, group in (("best", "paper best"), ("mean", "paper")):
            for metric in [m for m in DETECTION if m in metrics or m == "mAP"] + [MIOU]:
                column = [_paper_cell(values, metric, which) for values in published]
                if all(math.isnan(cell.mean) for cell in column):
                    continue   # the table does not publish this figure
                columns.append(f"{group} {metric}")
                for index, cell in enumerate(column):
                    cells[index].append(cell)
    counts = {len(row.jobs) for row in rows}
    spread = ", the trainings' means" if len(groups) > 2 else ""
    title = f"{title}: best of {'/'.join(map(str, sorted(counts)))} training(s), all evaluations{spread}, mean ± std" + \
        (f"; paper: {paper.title}" if paper else "")
    # In the published table's precision: an ablation's 0.1-0.3 point effects vanish at one decimal.
    return ResultTable(title=title, row_header="setting", rows=tuple(row_labels(rows)),
                       columns=tuple(columns), cells=tuple(tuple(row) for row in cells),
                       decimals=paper.decimals if paper is not None else 1)

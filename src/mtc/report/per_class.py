"""Per-class AP of each report row: the supplement's per-class breakdown of Table 1.

For each row with 3D detections and each threshold of :data:`PER_CLASS_THRESHOLDS`: the AP of every
class (``AP@0.25/<class>`` of the evaluations), mean ± std over the row's trainings (each training's
mean over its evaluations first, as the ``trainings`` columns of the main table; sample std). Where
the sweep reproduces Table 1, the paper's per-class row of the same cascade follows each row
(``per_class_ap25`` / ``per_class_ap50`` of ``paper_results.yaml``: its best model, SUN RGB-D --
each row averages to Table 1's "best" column), after the row's own best training (by mean mAP, as
the main table picks it; the mean over its evaluations), which is what it compares with.

Per class is where the synthetic rooms' *shape twins* show (:mod:`mtc.data.synth.objects`): table /
desk and dresser / night_stand have one geometry, so a 3D-only cascade confuses them and a cascade
that reads the image can tell them apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from .paper import PaperTable, load_paper_results
from .stage_logs import percent_mean_std
from .stats import Row

__all__ = ["PER_CLASS_THRESHOLDS", "PerClass", "per_class_ap", "per_class_markdown"]

PER_CLASS_THRESHOLDS = ("AP@0.25", "AP@0.50")
_PAPER_SECTIONS = {"AP@0.25": "per_class_ap25", "AP@0.50": "per_class_ap50"}
_TABLE1 = "table1_sota"


@dataclass(frozen=True)
class PerClass:
    """One row's per-class AP at one threshold: ``values`` ``{class: (mean, std)}`` fractions over
    ``trainings``; ``paper`` ``{class: percent}`` of the same cascade's best model in the paper (None:
    none); ``best`` ``{class: fraction}`` of the row's best training ``best_job``, where ``paper`` is set."""

    label: str
    threshold: str
    trainings: int
    values: dict[str, tuple[float, float]]
    paper: dict[str, float] | None = None
    best: dict[str, float] | None = None
    best_job: str | None = None


def _paper_row(threshold: str, row: Row, paper: PaperTable | None) -> dict[str, float] | None:
    if paper is None or paper.section != _TABLE1:
        return None
    key = paper.key(row.config, row.variant)
    results = load_paper_results()
    published = results.get(_PAPER_SECTIONS[threshold], {}).get(key[0] if key else None)
    return dict(zip(results["classes"], published)) if published else None


def per_class_ap(rows: Sequence[Row], labels: Sequence[str], paper: PaperTable | None = None,
                 thresholds: Sequence[str] = PER_CLASS_THRESHOLDS) -> list[PerClass]:
    """Every (row, threshold) whose trainings all report per-class AP at that threshold."""
    found = []
    for threshold in thresholds:
        for label, row in zip(labels, rows):
            result = row.trainings
            if result is None:
                continue
            prefix = f"{threshold}/"
            classes = [key[len(prefix):] for key in result.mean if key.startswith(prefix)]
            if not classes:
                continue
            values = {name: (result.mean[prefix + name], result.std.get(prefix + name, math.nan)) for name in classes}
            published = _paper_row(threshold, row, paper)
            best = {name: row.best.mean.get(prefix + name, math.nan) for name in classes} if published else None
            found.append(PerClass(label, threshold, len(result.runs), values, published, best,
                                  row.best_job if published else None))
    return found


def _percent(mean: float, std: float) -> str:
    return "-" if math.isnan(mean) else percent_mean_std((mean, std))   # a class one training lacks: "-"


def per_class_markdown(entries: Sequence[PerClass]) -> str:
    """One Markdown table per threshold ('' when there are none); classes in the evaluation's order."""
    sections = []
    for threshold in dict.fromkeys(entry.threshold for entry in entries):
        group = [entry for entry in entries if entry.threshold == threshold]
        classes = list(dict.fromkeys(name for entry in group for name in entry.values))
        lines = [f"**Per-class {threshold}, mean ± std over trainings**", "",
                 "| setting | trainings | " + " | ".join(classes) + " |",
                 "|:---|---:|" + "---:|" * len(classes)]
        for entry in group:
            cells = [_percent(*entry.values.get(name, (math.nan, math.nan))) for name in classes]
            lines.append(f"| {entry.label} | {entry.trainings} | " + " | ".join(cells) + " |")
            if entry.paper:
                cells = [_percent(entry.best.get(name, math.nan), math.nan) for name in classes]
                best = f"best training ({entry.label}: job {entry.best_job})"
                lines.append(f"| {best} | 1 | " + " | ".join(cells) + " |")
                cells = [f"{entry.paper[name]:.1f}" if name in entry.paper else "-" for name in classes]
                lines.append(f"| paper, best model ({entry.label}) | | " + " | ".join(cells) + " |")
        sections.append("\n".join(lines) + "\n")
    return "\n".join(sections)

"""``mtc-report``'s body: a sweep folder in, ``report/`` out.

Writes ``report.md`` (the table, the 2D train / val gaps and the refinement gains of
:mod:`mtc.report.stage_logs`, the per-class AP of :mod:`mtc.report.per_class`, then the failed /
broken / unfinished jobs with their errors),
``report.csv`` (one line per row; figures in percent like the paper, ``<column> mean`` and
``<column> std``, the published numbers as ``paper <metric>`` alone), ``report.json`` (the table as fractions plus, per row, its jobs, best job and the
full mean/std of every metric; NaN as null), the training curves ``curves_<metric>.png``, and prints
the table with rich. Every file is written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from rich.console import Console

from ..io import atomic_write_text, unwritable_folder_problem
from .curves import write_training_curves
from .stage_logs import (Comparison, TrainingLogs, gaps_markdown, refinement_gains, refinements_markdown,
                         train_val_gaps)
from .paper import PaperTable, choose_paper_table
from .per_class import PerClass, per_class_ap, per_class_markdown
from .stats import DEFAULT_IGNORED_KEYS, Row, build_rows
from .sweep import Sweep, load_sweep
from .table import report_table, varied_keys

__all__ = ["Report", "make_report", "write_report"]


@dataclass(frozen=True)
class Report:
    sweep: Sweep
    rows: list[Row]
    paper: PaperTable | None
    folder: Path
    files: list[Path]


def _finite(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _problems(sweep: Sweep) -> list[str]:
    lines = []
    for status in ("failed", "broken", "incomplete"):
        for job in sweep.by_status(status):
            overrides = " ".join(f"{k}={v}" for k, v in job.overrides.items())
            reason = job.error or "no evaluation and no status.json (still running, killed, or evaluate=false)"
            lines.append(f"- job {job.name} ({overrides or 'no overrides'}): **{status}** — {reason}")
    return lines


def _variant_problems(rows: Sequence[Row], labels: Sequence[str]) -> list[str]:
    """A variant row that is not of its base row's trainings, or that is two variants under one name."""
    lines = []
    for label, row in zip(labels, rows):
        if row.jobs_without_variant:
            total = len(row.jobs) + len(row.jobs_without_variant)
            lines.append(f"- row {label}: job(s) {', '.join(row.jobs_without_variant)} have no evaluation/variants/"
                         f"{row.variant}/: **its figures are of {len(row.jobs)} of the setting's {total} trainings**, "
                         "the base row's of all (mtc-eval CKPT with the variant's overrides evaluates it)")
        if row.other_variant_overrides:
            seen = "; ".join(" ".join(overrides) or "none" for overrides in (row.variant_overrides,
                                                                               *row.other_variant_overrides))
            lines.append(f"- row {label}: the jobs evaluated variant {row.variant} with **different overrides** "
                         f"({seen}); its figures mix them")
    return lines


def _csv(table, rows: Sequence[Row]) -> str:
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    def percent(value) -> str:
        return "" if value is None or math.isnan(value) else f"{100 * value:.4f}"

    # A column's std only where it has one (the published numbers have none).
    with_std = [any(row[i].std is not None for row in table.cells) for i in range(len(table.columns))]
    header = ["setting", "variant", "trainings", "evaluations", "best_job"]
    for column, std in zip(table.columns, with_std):
        header += [f"{column} mean", f"{column} std"] if std else [column]
    writer.writerow(header)
    for name, row, cells in zip(table.rows, rows, table.cells):
        line = [name, row.variant or "", len(row.jobs), len(row.all.runs), row.best_job]
        for cell, std in zip(cells, with_std):
            line += [percent(cell.mean), percent(cell.std)] if std else [percent(cell.mean)]
        writer.writerow(line)
    return stream.getvalue()


def _json(sweep: Sweep, table, rows: Sequence[Row], paper: PaperTable | None, gaps: Sequence[Comparison] = (),
          refinements: Sequence[Comparison] = (), per_class: Sequence[PerClass] = ()) -> str:
    data = {
        "sweep": str(sweep.path), "paper_table": paper.section if paper else None, "table": table.to_json_dict(),
        "rows": [{"label": label, "setting": row.setting, "variant": row.variant,
                  "variant_overrides": list(row.variant_overrides), "jobs": list(row.jobs), "best_job": row.best_job,
                  "headline": row.headline,
                  "best": {"mean": row.best.mean, "std": row.best.std, "evaluations": len(row.best.runs)},
                  "all": {"mean": row.all.mean, "std": row.all.std, "evaluations": len(row.all.runs)},
                  "trainings": {"mean": row.trainings.mean, "std": row.trainings.std} if row.trainings else None}
                 for label, row in zip(table.rows, rows)],
        "train_val_gaps": [{"setting": g.label, "stage": g.subject[0], "head": g.subject[1], "trainings": g.trainings,
                            "train": g.a, "train_source": g.a_source, "val": g.b, "gap": g.difference,
                            "paper_train": g.paper_a}
                           for g in gaps],
        "refinement": [{"setting": r.label, "metric": r.subject[0], "trainings": r.trainings, "proposer": r.b,
                        "refiner": r.a, "gain": r.difference} for r in refinements],
        "per_class": [{"setting": c.label, "threshold": c.threshold, "trainings": c.trainings,
                       "values": {name: {"mean": mean, "std": std} for name, (mean, std) in c.values.items()},
                       "paper": c.paper, "best": c.best, "best_job": c.best_job} for c in per_class],
        "jobs": [{"name": job.name, "status": job.status, "error": job.error, "overrides": job.overrides,
                  "seconds": job.seconds} for job in sweep.jobs],
    }
    return json.dumps(_finite(data), indent=2, allow_nan=False) + "\n"


def make_report(path: str | Path, out: str | Path | None = None, ignored_keys: Sequence[str] = DEFAULT_IGNORED_KEYS,
                group_by: Sequence[str] | None = None, console: Console | None = None) -> Report:
    """Read the sweep at ``path`` and write its report to ``out`` (default ``<path>/report``).

    Raises:
        SweepError: ``path`` is not a multirun folder.
        ValueError: no job of the sweep completed (the message lists why each did not).
    """
    sweep = load_sweep(path)
    folder = Path(out) if out is not None else sweep.path / "report"
    problem = unwritable_folder_problem(folder)
    if problem:  # before the table, not after it (a traceback)
        raise ValueError(f"{folder}: cannot write the report there: {problem}")
    rows = build_rows(sweep, ignored_keys, group_by)
    problems = _problems(sweep)
    if not rows:
        raise ValueError(f"{sweep.path}: no job completed an evaluation:\n" + "\n".join(problems))
    experiments = {job.overrides.get("experiment") for job in sweep.jobs} - {None}
    paper = choose_paper_table([(row.config, row.variant) for row in rows], varied_keys(rows),
                               experiment=" ".join(sorted(experiments)) or None)
    table = report_table(rows, paper, title=f"sweep {sweep.path.resolve().name}")
    problems += _variant_problems(rows, table.rows)
    table.print(console)   # None: a console wide enough for the table
    for line in problems:
        (console or Console()).print(line.replace("**", ""), markup=False)

    seconds = {job.name: job.seconds for job in sweep.jobs if job.seconds is not None}

    def wall_time(row: Row) -> str:
        times = [seconds[name] for name in row.jobs if name in seconds]
        return f"; {sum(times) / len(times) / 60:.1f} min per job" if times and row.variant is None else ""

    details = [f"- {label}: {len(row.jobs)} training(s) (jobs {', '.join(row.jobs)}), {len(row.all.runs)} "
               f"evaluation(s); best job {row.best_job} by {row.headline}{wall_time(row)}"
               for label, row in zip(table.rows, rows)]
    common = sorted(set.intersection(*(set(row.setting.items()) for row in rows)))
    if common:
        details.append("- overrides of every row: " + " ".join(f"`{k}={v}`" for k, v in common))
    markdown = table.to_markdown() + "\n" + "\n".join(details) + "\n"
    logs = TrainingLogs()   # each job's CSV read once, for the sections and the curves
    gaps = train_val_gaps(sweep, rows, table.rows, logs, paper)
    refinements = refinement_gains(sweep, rows, table.rows, logs)
    per_class = per_class_ap(rows, table.rows, paper)
    for section in (gaps_markdown(gaps), refinements_markdown(refinements), per_class_markdown(per_class)):
        if section:
            markdown += "\n" + section
    if problems:
        markdown += "\n**Jobs without results**\n\n" + "\n".join(problems) + "\n"
    curves: dict[str, dict] = {}
    for label, row in zip(table.rows, rows):
        if row.variant is None:   # a variant has the training curves of its setting
            jobs = [job for job in sweep.jobs if job.name in row.jobs]
            curves[label] = {job.name: logs(job.path) for job in jobs}
    if logs.unreadable:
        markdown += "\n**Files left out**\n\n" + "\n".join(f"- {line}" for line in logs.unreadable) + "\n"
        for line in logs.unreadable:
            (console or Console()).print(f"left out: {line}", markup=False, soft_wrap=True)
    files = [atomic_write_text(folder / "report.md", markdown),
             atomic_write_text(folder / "report.csv", _csv(table, rows)),
             atomic_write_text(folder / "report.json", _json(sweep, table, rows, paper, gaps, refinements, per_class))]
    files += write_training_curves(curves, folder)
    return Report(sweep=sweep, rows=rows, paper=paper, folder=folder, files=files)


def write_report(path: str | Path, **kwargs) -> Path:
    """:func:`make_report`, returning the report folder."""
    return make_report(path, **kwargs).folder

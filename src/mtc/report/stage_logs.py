"""Per-stage figures a sweep's jobs logged while training, per setting: the 2D train / val gap of the
paper's Table 2, and 3D AP before and after refinement.

**The 2D gap.** For each trained setting (not its inference-time variants) and each 2D stage with a probability
head: the head's mIoU on the training data against its mIoU in the job's evaluation
(``<stage>/<head>/mIoU`` of ``evaluation/metrics.json``: the validation split, eval mode), and their
difference. Mean ± std over the setting's trainings (sample std, ddof 1). The training side is, where
every training of the setting has it, the evaluation of the training split (``eval.train_split``:
``evaluation/train_split/metrics.json``, the training scenes loaded as the validation scenes are, eval
mode: the paper's "performance on train set"); otherwise the training batches of the last logged epoch
(``train/<stage>/<head>/mIoU`` in the job's CSV log: augmented scenes, training mode, fusion dropout
on, as the stage saw them), a noisier stand-in. A Painter trained as a run of its own
(``<job>/painter/``, PointPainting cascades) has its log and evaluations there.

Table 2's claim is about this gap: a Refiner trained on the auxiliary head's probabilities sees
inputs whose train / test quality differs less than the DL3 head's.

**Refinement.** For each trained setting whose cascade has a Proposer and a Refiner: the last
validation epoch's ``val/proposer/<metric>`` and ``val/refiner/<metric>`` (one point-sampling pass
each, on the same proposals), and the Refiner's gain over the proposals it was given. This separates
what the Refiner adds from how well the cascade's Proposer itself trained (the Proposer of a joint
cascade gets the Refiner's gradients too, so it is not the Proposer of the ``3d`` row).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from ..engine.evaluate import TRAIN_SPLIT_EVALUATION
from .curves import read_training_curves
from .paper import FACETS, TRAIN_MIOU, PaperTable
from .stats import SEGMENTATION_STAGES, Row
from .sweep import PAINTER_RUN, Job, Sweep, read_metrics

__all__ = ["TrainingLogs", "Comparison", "percent_mean_std", "GAP_HEADS", "train_val_gaps", "gaps_markdown",
           "REFINEMENT_METRICS", "refinement_gains", "refinements_markdown", "TRAIN_SPLIT", "TRAINING_BATCHES"]

GAP_HEADS = ("dl3", "aux")
# Where a gap's training side was measured (Comparison.a_source).
TRAIN_SPLIT = "train split (eval mode)"
TRAINING_BATCHES = "training batches (last epoch)"


class TrainingLogs:
    """Each job folder's training curves (:func:`read_training_curves`) and the mean figures of its
    training-split evaluation (``evaluation/train_split/metrics.json``), each read once per report."""

    def __init__(self) -> None:
        self._curves: dict[Path, dict[str, dict[int, float]]] = {}
        self._train_split: dict[Path, dict[str, float]] = {}
        # Why a file was left out: one job's unreadable log must not cost the sweep its report.
        self.unreadable: list[str] = []

    def __call__(self, folder: Path) -> dict[str, dict[int, float]]:
        if folder not in self._curves:
            try:
                self._curves[folder] = read_training_curves(folder)
            except ValueError as error:
                self.unreadable.append(f"{error} (its curves and training-batch figures are left out)")
                self._curves[folder] = {}
        return self._curves[folder]

    def train_split(self, folder: Path) -> dict[str, float]:
        """``{metric: mean}`` of the folder's training-split evaluation; empty when it has none."""
        if folder not in self._train_split:
            path = folder / "evaluation" / TRAIN_SPLIT_EVALUATION / "metrics.json"
            try:
                self._train_split[folder] = read_metrics(path).mean if path.is_file() else {}
            except ValueError as error:
                self.unreadable.append(f"{error} (left out)")
                self._train_split[folder] = {}
        return self._train_split[folder]


@dataclass(frozen=True)
class Comparison:
    """Two figures of one setting, per training: ``a``, ``b`` and ``difference`` (a - b), each as
    (mean, std) fractions over the trainings. A gap: a = train, b = evaluation, of ``subject``
    ("seg3dto2d", "dl3"); a refinement: a = Refiner, b = Proposer, of ``subject`` ("mAP",)."""

    label: str
    subject: tuple[str, ...]
    trainings: int
    a: tuple[float, float]
    b: tuple[float, float]
    difference: tuple[float, float]
    a_source: str | None = None   # a gap: where its train side was measured (TRAIN_SPLIT / TRAINING_BATCHES)
    paper_a: float | None = None  # a gap: the paper's train mIoU of this setting and head (fraction), if published

    @classmethod
    def of(cls, label: str, subject: tuple[str, ...], a: Sequence[float], b: Sequence[float],
           a_source: str | None = None, paper_a: float | None = None) -> Comparison:
        return cls(label, subject, len(a), _mean_std(a), _mean_std(b), _mean_std([x - y for x, y in zip(a, b)]),
                   a_source, paper_a)


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else math.nan


def _log_folder(job_path: Path, stage: str) -> Path:
    painter_run = job_path / PAINTER_RUN
    return painter_run if stage == "painter" and painter_run.is_dir() else job_path


def _last_epoch(curve: dict[int, float]) -> float:
    return curve[max(curve)]


def _trained_settings(sweep: Sweep, rows: Sequence[Row], labels: Sequence[str]) -> Iterator[tuple[str, Row, list[Job]]]:
    """``(label, row, its trainings' jobs)`` of every row that is a trained setting, not a variant."""
    jobs = {job.name: job for job in sweep.jobs}
    for label, row in zip(labels, rows):
        if row.variant is None and row.trainings is not None:
            yield label, row, [jobs[name] for name in row.jobs]


def train_val_gaps(sweep: Sweep, rows: Sequence[Row], labels: Sequence[str],
                   logs: TrainingLogs | None = None, paper: PaperTable | None = None) -> list[Comparison]:
    """Every (setting, 2D stage, head) whose trainings all have a train mIoU (an evaluation of the
    training split, else a logged one) and were evaluated; one source for all trainings of a setting.
    ``paper``: the matched table, whose train mIoU (Table 2's) goes with the Seg3Dto2D head that the
    setting's Refiner fuses in training."""
    logs = logs or TrainingLogs()
    gaps = []
    for label, row, jobs in _trained_settings(sweep, rows, labels):
        published = (paper.lookup(row.config) if paper is not None else None) or {}
        for stage in SEGMENTATION_STAGES:
            for head in GAP_HEADS:
                key = f"{stage}/{head}/mIoU"
                if key not in row.trainings.mean:
                    continue
                paper_train = published.get(TRAIN_MIOU)
                fused = stage == "seg3dto2d" and FACETS["fusion_train"](row.config) == head
                paper_a = paper_train.mean / 100.0 if paper_train is not None and fused else None
                val = [job.metrics.mean[key] for job in jobs]
                evaluated = [logs.train_split(_log_folder(job.path, stage)).get(key) for job in jobs]
                if all(value is not None for value in evaluated):
                    gaps.append(Comparison.of(label, (stage, head), evaluated, val, TRAIN_SPLIT, paper_a))
                    continue
                curves = [logs(_log_folder(job.path, stage)).get(f"train/{key}") for job in jobs]
                if all(curves):
                    gaps.append(Comparison.of(label, (stage, head), [_last_epoch(c) for c in curves], val,
                                              TRAINING_BATCHES, paper_a))
    return gaps


REFINEMENT_METRICS = ("AP@0.25", "AP@0.50", "mAP")


def refinement_gains(sweep: Sweep, rows: Sequence[Row], labels: Sequence[str],
                     logs: TrainingLogs | None = None) -> list[Comparison]:
    """Every (setting, metric) whose trainings all logged both the Proposer's and the Refiner's figure."""
    logs = logs or TrainingLogs()
    found = []
    for label, _, jobs in _trained_settings(sweep, rows, labels):
        curves = [logs(job.path) for job in jobs]
        for metric in REFINEMENT_METRICS:
            pairs = [(c.get(f"val/proposer/{metric}"), c.get(f"val/refiner/{metric}")) for c in curves]
            if not pairs or any(not proposer or not refiner for proposer, refiner in pairs):
                continue
            proposer = [_last_epoch(p) for p, _ in pairs]
            refiner = [_last_epoch(r) for _, r in pairs]
            found.append(Comparison.of(label, (metric,), refiner, proposer))
    return found


def percent_mean_std(value: tuple[float, float]) -> str:
    """A (mean, std) fraction as "12.3 ± 0.4" percent ("12.3" without a std); the report's tables share it."""
    mean, std = value
    return f"{100 * mean:.1f}" + ("" if math.isnan(std) else f" ± {100 * std:.1f}")


def gaps_markdown(gaps: Sequence[Comparison]) -> str:
    """The gaps as a Markdown table ('' when there are none)."""
    if not gaps:
        return ""
    published = any(g.paper_a is not None for g in gaps)  # Table 2's sweeps: the paper's train mIoU beside
    lines = ["**2D mIoU, train vs evaluation (Table 2's gap), mean ± std over trainings**", "",
             "| setting | stage | head | trainings | train mIoU | measured on | evaluation mIoU | gap |"
             + (" paper train mIoU |" if published else ""),
             "|:---|:---|:---|---:|---:|:---|---:|---:|" + ("---:|" if published else "")]
    for g in gaps:
        paper = ("" if not published else f" {'-' if g.paper_a is None else f'{100 * g.paper_a:.2f}'} |")
        lines.append(f"| {g.label} | {' | '.join(g.subject)} | {g.trainings} | {percent_mean_std(g.a)} | "
                     f"{g.a_source} | {percent_mean_std(g.b)} | {percent_mean_std(g.difference)} |{paper}")
    return "\n".join(lines) + "\n"


def refinements_markdown(refinements: Sequence[Comparison]) -> str:
    """The refinement gains as a Markdown table ('' when there are none)."""
    if not refinements:
        return ""
    lines = ["**3D AP before and after refinement, last validation epoch (one pass), mean ± std over trainings**",
             "", "| setting | metric | trainings | Proposer | Refiner | gain |", "|:---|:---|---:|---:|---:|---:|"]
    lines += [f"| {r.label} | {r.subject[0]} | {r.trainings} | {percent_mean_std(r.b)} | "
              f"{percent_mean_std(r.a)} | {percent_mean_std(r.difference)} |" for r in refinements]
    return "\n".join(lines) + "\n"

"""Settings and the paper's statistics over them.

A *setting* is what a row of a paper table stands for: the job's overrides minus the seed-like keys
(``seed`` by default -- the protocol repeats each setting with different training seeds), or, with
``group_by``, just the values of the given keys. The jobs of one setting are its *trainings*; each
training was evaluated K times (point-sampling seeds). Per row (§4.1 of the paper):

* ``all``: mean ± std over every evaluation of every training (the paper's number in parentheses;
  25 evaluations with the full protocol). Sample std (ddof 1), as everywhere in mtc.
* ``best``: the training with the highest mean headline figure over its own evaluations (3D mAP;
  for a cascade without 3D output the mIoU of its last 2D stage's output head), with that
  training's mean ± std (the paper's main number). NaN headlines never win.
* ``trainings``: mean ± std over the trainings' own means -- the spread between training seeds,
  which ``all`` mixes with the spread between evaluations of one model.

Inference-time variants of the trained models (evaluation/variants/<name>/) make extra rows of the
same setting (in the order of the configuration's ``eval.variants``), computed the same way from the variants' evaluations (the best training of a variant
row is chosen by the variant's own headline).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from omegaconf import OmegaConf

from ..evaluation.repeated import RepeatedResult, summarize_runs
from .paper import cascade_stages, config_value
from .sweep import Job, Sweep, natural_key

__all__ = ["DEFAULT_IGNORED_KEYS", "Row", "setting_of", "group_jobs", "headline_key", "segmentation_keys",
           "build_rows", "apply_overrides"]

DEFAULT_IGNORED_KEYS: tuple[str, ...] = ("seed",)
SEGMENTATION_STAGES = ("painter", "seg3dto2d")
PROBABILITY_HEADS = ("dl3", "aux", "dl3+aux")


@dataclass(frozen=True)
class Row:
    """One row of the report: a setting (optionally one inference-time variant of it).

    Attributes:
        setting: ``{key: value}`` overrides that define the setting.
        variant: the variant's name, None for the trained configuration itself.
        jobs: the trainings' job names.
        config: the resolved configuration of the best training (variant overrides applied).
        headline: the metric that picks the best training.
        all: every evaluation of every training (seeds are ``"<job>:<seed>"``).
        best: the best training's evaluations; ``best_job`` its job name.
        segmentation: ``{stage: metric key}`` of each 2D stage's output-head mIoU.
        variant_overrides: the variant's ``key=value`` overrides (empty for no variant).
        trainings: one "run" per training, its mean over its evaluations (seeds are the job names).
        jobs_without_variant: the jobs of the setting that have no evaluation of this variant (its row
            then averages other trainings than the base row: said in the report).
        other_variant_overrides: overrides of a variant of the same name in other jobs than the
            first that differ from ``variant_overrides`` (one name, two variants: said in the report).
    """

    setting: dict[str, str]
    variant: str | None
    jobs: tuple[str, ...]
    config: dict
    headline: str | None
    all: RepeatedResult
    best: RepeatedResult
    best_job: str
    segmentation: dict[str, str] = field(default_factory=dict)
    variant_overrides: tuple[str, ...] = ()
    trainings: RepeatedResult | None = None
    jobs_without_variant: tuple[str, ...] = ()
    other_variant_overrides: tuple[tuple[str, ...], ...] = ()


def setting_of(job: Job, ignored_keys: Sequence[str] = DEFAULT_IGNORED_KEYS,
               group_by: Sequence[str] | None = None) -> tuple[tuple[str, str], ...]:
    """The setting a job belongs to, as sorted ``(key, value)`` pairs. With ``group_by``, the values of
    those keys (from the overrides, else the resolved config; "?" where neither has it)."""
    if group_by:
        values = []
        for key in group_by:
            value = job.overrides.get(key)
            if value is None:
                found = config_value(job.config, key)
                value = "?" if found is None else str(found)
            values.append((key, value))
        return tuple(values)
    return tuple(sorted((k, v) for k, v in job.overrides.items() if k not in set(ignored_keys)))


def group_jobs(jobs: Sequence[Job], ignored_keys: Sequence[str] = DEFAULT_IGNORED_KEYS,
               group_by: Sequence[str] | None = None) -> dict[tuple, list[Job]]:
    """Jobs by setting. Settings in the order the sweep's preset lists their values (its
    ``hydra.sweeper.params``: a table's rows in the paper's order, whatever the job folders are
    called), the rest -- and settings that order cannot tell apart -- in the order of their first job."""
    absent = object()
    for key in group_by or ():  # a typo would put every job in one "?" row
        if jobs and all(key not in job.overrides and config_value(job.config, key, absent) is absent for job in jobs):
            raise ValueError(f"--group-by {key}: no job has this key in its overrides or its configuration")
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        groups.setdefault(setting_of(job, ignored_keys, group_by), []).append(job)
    params = next((job.sweep_params for job in jobs if job.sweep_params), {})

    def listed_order(setting: tuple) -> tuple[int, ...]:
        values = dict(setting)
        return tuple(listed.index(values[key]) if values.get(key) in listed else len(listed)
                     for key, listed in params.items())

    return dict(sorted(groups.items(), key=lambda item: listed_order(item[0])))   # stable: ties keep job order


def apply_overrides(config: Mapping, overrides: Sequence[str]) -> dict:
    """``config`` with ``key=value`` dotted overrides merged in (a variant's configuration)."""
    if not overrides:
        return dict(config)
    merged = OmegaConf.merge(OmegaConf.create(dict(config)), OmegaConf.from_dotlist(list(overrides)))
    return OmegaConf.to_container(merged, resolve=False)


def segmentation_keys(config: Mapping, metrics: Mapping[str, float]) -> dict[str, str]:
    """``{stage: "<stage>/<head>/mIoU"}`` for each 2D stage of the cascade, in cascade order. The
    head is the one handed on: the Refiner's ``fusion_test`` for the stage it fuses (when that is a
    probability head), else the stage's ``output_head``. Without a config, every stage found in the
    metrics with its ``dl3`` head."""
    # A painted cascade's Painter is not one of its stages (it ran before, as its own run) but is its first 2D network.
    painter = ["painter"] if config_value(config, "cascade.painter", False) else []
    stages = [s for s in painter + cascade_stages(config) if s in SEGMENTATION_STAGES] or \
        [s for s in SEGMENTATION_STAGES if f"{s}/dl3/mIoU" in metrics]
    keys = {}
    for stage in stages:
        head = config_value(config, f"{stage}.output_head", "dl3")
        if "refiner" in cascade_stages(config) and config_value(config, "refiner.segmentation_stage") == stage \
                and config_value(config, "refiner.fusion_test") in PROBABILITY_HEADS:
            head = config_value(config, "refiner.fusion_test")
        if f"{stage}/{head}/mIoU" in metrics:
            keys[stage] = f"{stage}/{head}/mIoU"
    return keys


def headline_key(config: Mapping, metrics: Mapping[str, float]) -> str | None:
    """The figure that ranks trainings: ``mAP`` when detected, else the last 2D stage's mIoU."""
    if "mAP" in metrics:
        return "mAP"
    segmentation = segmentation_keys(config, metrics)
    return list(segmentation.values())[-1] if segmentation else None


def _pool(results: Sequence[tuple[str, RepeatedResult]]) -> RepeatedResult:
    """Every evaluation of every training as one RepeatedResult (metrics all of them report)."""
    common = set.intersection(*(set(result.mean) for _, result in results))
    runs, seeds = [], []
    for job, result in results:
        for seed, run in zip(result.seeds, result.runs):
            runs.append({key: value for key, value in run.items() if key in common})
            seeds.append(f"{job}:{seed}")
    return summarize_runs(runs, seeds, ddof=results[0][1].ddof)


def _per_training(results: Sequence[tuple[str, RepeatedResult]]) -> RepeatedResult:
    """Each training's mean as one run (metrics all of them report)."""
    common = set.intersection(*(set(result.mean) for _, result in results))
    runs = [{key: value for key, value in result.mean.items() if key in common} for _, result in results]
    return summarize_runs(runs, [job for job, _ in results], ddof=results[0][1].ddof)


def _row(setting: dict, variant: str | None, trainings: list[tuple[Job, dict, RepeatedResult]],
         variant_overrides: Sequence[str] = (), jobs_without_variant: tuple[str, ...] = (),
         other_variant_overrides: tuple[tuple[str, ...], ...] = ()) -> Row:
    def score(item) -> float:
        _, config, result = item
        key = headline_key(config, result.mean)
        value = result.mean.get(key, math.nan) if key else math.nan
        return -math.inf if math.isnan(value) else value

    best_job, best_config, best = max(trainings, key=score)   # max keeps the first of equals
    return Row(setting=setting, variant=variant, jobs=tuple(job.name for job, _, _ in trainings),
               config=best_config, headline=headline_key(best_config, best.mean),
               all=_pool([(job.name, result) for job, _, result in trainings]), best=best, best_job=best_job.name,
               segmentation=segmentation_keys(best_config, best.mean), variant_overrides=tuple(variant_overrides),
               trainings=_per_training([(job.name, result) for job, _, result in trainings]),
               jobs_without_variant=jobs_without_variant, other_variant_overrides=other_variant_overrides)


def build_rows(sweep: Sweep, ignored_keys: Sequence[str] = DEFAULT_IGNORED_KEYS,
               group_by: Sequence[str] | None = None) -> list[Row]:
    """The report's rows from the completed jobs: each setting, then its variants (by name)."""
    rows = []
    for setting, jobs in group_jobs(sweep.by_status("completed"), ignored_keys, group_by).items():
        rows.append(_row(dict(setting), None, [(job, job.config, job.metrics) for job in jobs]))
        # In the order the configuration lists them (eval.variants), the rest in natural order.
        listed = list(config_value(jobs[0].config, "eval.variants", {}) or {})
        names = sorted({name for job in jobs for name in job.variants},
                       key=lambda name: (listed.index(name) if name in listed else len(listed), natural_key(name)))
        for name in names:
            trainings = [(job, apply_overrides(job.config, job.variants[name].overrides), job.variants[name].metrics)
                         for job in jobs if name in job.variants]
            overrides = next(job.variants[name].overrides for job in jobs if name in job.variants)
            others = {tuple(job.variants[name].overrides) for job in jobs if name in job.variants} - {tuple(overrides)}
            rows.append(_row(dict(setting), name, trainings, overrides,
                             jobs_without_variant=tuple(job.name for job in jobs if name not in job.variants),
                             other_variant_overrides=tuple(sorted(others))))
    return rows

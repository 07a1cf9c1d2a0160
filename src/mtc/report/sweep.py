"""Reading a Hydra multirun: one :class:`Job` per job folder, gathered in a :class:`Sweep`.

A sweep folder holds one folder per job (``hydra.sweep.subdir`` = the job number, see
conf/hydra/default.yaml), each with::

    .hydra/overrides.yaml            the job's command-line overrides (written by Hydra)
    .hydra/hydra.yaml                optional: the sweep's ``hydra.sweeper.params`` (a preset's rows, in
                                     the order the preset lists them: the report's row order)
    config.yaml                      the resolved configuration (written by mtc-train)
    status.json                      optional: {"status": "completed" | "failed", "error", "seconds", ...}
    evaluation/metrics.json          RepeatedResult.to_dict(): every metric of every evaluation
    evaluation/variants/<name>/metrics.json, overrides.json
                                     optional: inference-time variants of the same trained model
    csv/version_*/metrics.csv        optional: the CSVLogger's training curves

A job is ``completed`` (it has an evaluation), ``failed`` (status.json says so; its error is kept),
``broken`` (a file it has cannot be read: corrupt JSON or YAML, wrong layout; the reason is kept) or
``incomplete`` (no evaluation and no failure recorded: still running, killed, or evaluate=false).
Only a folder without any job is an error (:class:`SweepError`). The sweep's own
``failures.json`` (:mod:`mtc.engine.job_status`: ``[{"job", "overrides", "error", ...}]``) fills in
jobs that failed before writing a status.json of their own (those without a folder included); a
job's status.json, where there is one, is the record trusted.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..cli.values import split_override
from ..engine.pointpainting import PAINTER_RUN
from ..evaluation.repeated import RepeatedResult, summarize_runs

__all__ = ["SweepError", "Variant", "Job", "Sweep", "load_sweep", "load_job", "read_metrics", "natural_key"]


class SweepError(ValueError):
    """A folder that is not a multirun (no job folders); the message names the folder."""


class _Unreadable(ValueError):
    """A job file that exists but cannot be used; the message names the file."""


@dataclass(frozen=True)
class Variant:
    """An inference-time variant of a job's trained model (evaluation/variants/<name>/)."""

    name: str
    overrides: tuple[str, ...]
    metrics: RepeatedResult


@dataclass
class Job:
    """One job of a multirun.

    Attributes:
        path: the job folder; ``name`` its folder name (the job number).
        overrides: the job's overrides, ``{key: value}`` as strings in Hydra's syntax ("cascade": "3d").
        status: completed | failed | broken | incomplete (module doc).
        error: why a job failed or is broken ("" otherwise).
        config: the resolved configuration as plain containers ({} when missing).
        metrics: the evaluation (None unless completed).
        variants: its inference-time variants, by name.
        seconds: the run time status.json reports, if any.
        sweep_params: the preset's swept values, ``{key: (value, ...)}`` in its order (Hydra's
            ``hydra.sweeper.params``, ``+``/``~`` stripped from the keys as in ``overrides``); {} when
            the job has no hydra.yaml or it cannot be read (the order is cosmetic, never an error).
    """

    path: Path
    overrides: dict[str, str] = field(default_factory=dict)
    status: str = "incomplete"
    error: str = ""
    config: dict = field(default_factory=dict)
    metrics: RepeatedResult | None = None
    variants: dict[str, Variant] = field(default_factory=dict)
    seconds: float | None = None
    sweep_params: dict[str, tuple[str, ...]] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.path.name


@dataclass(frozen=True)
class Sweep:
    """The jobs of a multirun folder, in job-number order."""

    path: Path
    jobs: tuple[Job, ...]

    def by_status(self, status: str) -> list[Job]:
        return [job for job in self.jobs if job.status == status]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise _Unreadable(f"{path}: cannot read JSON ({error})") from None


def _read_yaml(path: Path) -> Any:
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise _Unreadable(f"{path}: cannot read YAML ({str(error).splitlines()[0]})") from None


def _number(value: Any) -> float:
    # JSON has no NaN; metrics.json writers may have stored null for an undefined figure.
    return math.nan if value is None else float(value)


def read_metrics(path: Path) -> RepeatedResult:
    """A RepeatedResult back from its ``to_dict()`` JSON (``metrics.json``)."""
    data = _read_json(path)
    try:
        runs = tuple({str(k): _number(v) for k, v in run.items()} for run in data["runs"])
        mean = {str(k): _number(v) for k, v in data["mean"].items()}
        std = {str(k): _number(v) for k, v in data["std"].items()}
        seeds = tuple(data["seeds"])
        ddof = int(data.get("ddof", 1))
    except (KeyError, TypeError, AttributeError, ValueError) as error:
        raise _Unreadable(f"{path}: not an evaluation (RepeatedResult.to_dict() with seeds, mean, std, runs): "
                          f"{type(error).__name__}: {error}") from None
    if len(runs) != len(seeds) or not runs:
        raise _Unreadable(f"{path}: {len(seeds)} seeds but {len(runs)} runs")
    return RepeatedResult(seeds=seeds, runs=runs, mean=mean, std=std, ddof=ddof)


def with_painter_run(job_path: Path, result: RepeatedResult) -> RepeatedResult:
    """``result`` plus the ``painter/*`` figures of the job's Painter run, if it has one.

    A painted cascade trains and evaluates its Painter as a run of its own (``<job>/painter/``,
    :mod:`mtc.engine.pointpainting`); the Painter's 2D figures do not depend on the cascade's
    point-sampling seed, so its mean joins every run."""
    path = job_path / PAINTER_RUN / "evaluation" / "metrics.json"
    if not path.is_file():
        return result
    painter = read_metrics(path)
    extra = {key: value for key, value in painter.mean.items() if key.startswith("painter/") and key not in result.mean}
    if not extra:
        return result
    return summarize_runs([dict(run, **extra) for run in result.runs], result.seeds, ddof=result.ddof)


def _read_overrides(path: Path) -> dict[str, str]:
    """``key=value`` strings (Hydra's overrides.yaml) as a dict; ``+key``/``++key`` lose their prefix."""
    items = _read_yaml(path) if path.is_file() else []
    if items is None:
        items = []
    if not isinstance(items, list) or not all(isinstance(item, str) for item in items):
        raise _Unreadable(f"{path}: overrides must be a list of 'key=value' strings")
    return dict(split_override(item) for item in items)


def _read_sweep_params(path: Path) -> dict[str, tuple[str, ...]]:
    """``hydra.sweeper.params`` of a job's hydra.yaml as ``{key: (value, ...)}``; {} if unreadable.

    A value list is split at its commas: exact for the plain lists presets use ("3d,3d3d"); a sweep
    function (``range(0,3)``) stays one string and so matches no job's value."""
    try:
        params = ((_read_yaml(path) or {}).get("hydra") or {}).get("sweeper", {}).get("params") or {}
    except (_Unreadable, AttributeError):
        return {}
    if not isinstance(params, dict):
        return {}
    return {str(key).lstrip("+~"): tuple(part.strip() for part in str(values).split(","))
            for key, values in params.items()}


def _read_variants(folder: Path) -> dict[str, Variant]:
    variants = {}
    for path in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        overrides_path = path / "overrides.json"
        overrides = _read_json(overrides_path) if overrides_path.is_file() else []
        if not isinstance(overrides, list) or not all(isinstance(item, str) for item in overrides):
            raise _Unreadable(f"{overrides_path}: must be a JSON list of 'key=value' strings")
        variants[path.name] = Variant(path.name, tuple(overrides),
                                      with_painter_run(folder.parent.parent, read_metrics(path / "metrics.json")))
    return variants


def load_job(path: Path) -> Job:
    """One job folder; never raises for a job's own files (a broken job says why in ``error``)."""
    job = Job(path=Path(path))
    try:
        job.overrides = _read_overrides(job.path / ".hydra" / "overrides.yaml")
        job.sweep_params = _read_sweep_params(job.path / ".hydra" / "hydra.yaml")
        config = job.path / "config.yaml"
        if not config.is_file():
            config = job.path / ".hydra" / "config.yaml"
        if config.is_file():
            loaded = _read_yaml(config)
            if not isinstance(loaded, dict):
                raise _Unreadable(f"{config}: not a configuration mapping")
            job.config = loaded
        status = {}
        if (job.path / "status.json").is_file():
            status = _read_json(job.path / "status.json")
            if not isinstance(status, dict):
                raise _Unreadable(f"{job.path / 'status.json'}: must be a JSON object")
            job.seconds = status.get("seconds")
        metrics = job.path / "evaluation" / "metrics.json"
        if status.get("status") == "failed":
            job.status, job.error = "failed", str(status.get("error") or "failed (no error recorded)")
        elif status.get("status") == "running":
            # Its evaluation may be half done (metrics.json written, the variants not yet).
            job.error = f"status.json says running since {status.get('started', '?')}: still running, or killed"
        elif metrics.is_file():
            job.metrics = with_painter_run(job.path, read_metrics(metrics))
            _check_headlines(job.metrics, metrics)
            job.variants = _read_variants(job.path / "evaluation" / "variants")
            job.status = "completed"
        elif status.get("status") == "completed" and job.config.get("evaluate", True) is False:
            job.error = (f"trained with evaluate=false, so it has no evaluation (mtc-eval "
                         f"{job.path / 'checkpoints' / 'last.ckpt'} eval.output_dir={job.path / 'evaluation'} "
                         f"writes the one this report reads)")
        elif status.get("status") == "completed":
            job.status, job.error = "broken", f"status.json says completed but {metrics} is missing"
    except _Unreadable as error:
        job.status, job.error = "broken", str(error)
    return job


def _check_headlines(result: RepeatedResult, path: Path) -> None:
    """A NaN mAP or mIoU (a diverged training's, a split without ground truth) would rank nothing
    and blank the pooled columns: the job is broken, named with the file and the figure."""
    for index, run in enumerate(result.runs):
        for key, value in run.items():
            if (key == "mAP" or key.endswith("/mIoU")) and math.isnan(value):
                raise _Unreadable(f"{path}: {key} is NaN in evaluation {index + 1} of {len(result.runs)}")


def _is_job_folder(path: Path) -> bool:
    return path.is_dir() and ((path / ".hydra").is_dir() or (path / "status.json").is_file()
                              or (path / "evaluation").is_dir())


def _merge_failures(path: Path, jobs: list[Job]) -> list[Job]:
    """Jobs that ``failures.json`` lists as failed and that have no record of their own."""
    file = path / "failures.json"
    try:
        entries = _read_json(file) if file.is_file() else []
    except _Unreadable:
        return jobs   # the per-job files are the record to trust; a torn failures.json adds nothing
    by_name = {job.name: job for job in jobs}
    for entry in entries if isinstance(entries, list) else []:
        if not isinstance(entry, dict) or "job" not in entry:
            continue
        name = str(entry["job"])
        job = by_name.get(name)
        if job is None:
            overrides = entry.get("overrides") if isinstance(entry.get("overrides"), list) else []
            job = by_name[name] = Job(path=path / name, overrides=dict(split_override(str(o)) for o in overrides))
            jobs.append(job)
        if job.status == "incomplete":
            job.status, job.error = "failed", str(entry.get("error") or "failed (listed in failures.json)")
    return jobs


def load_sweep(path: str | Path) -> Sweep:
    """Every job of the multirun folder ``path`` (numbered job folders first, in number order).

    Raises:
        SweepError: ``path`` is missing, not a folder, or holds no job folder.
    """
    path = Path(path)
    if not path.is_dir():
        raise SweepError(f"{path} is not a folder: give the sweep folder of a multirun "
                         f"(outputs/<task>/multiruns/<time>)")
    if _is_job_folder(path):
        # A single run: its painter/ subfolder (a painted cascade's Painter run) looks like a job,
        # and was reported as the whole "sweep".
        raise SweepError(f"{path} is a single run, not a multirun folder: its tables are in {path / 'evaluation'}; "
                         f"give the folder that holds a multirun's jobs (outputs/<task>/multiruns/<time>)")
    # Hidden folders are not jobs (scripts/benchmark_cpu.sh prepares the data in .prepare/).
    folders = [child for child in path.iterdir()
               if _is_job_folder(child) and child.name != "report" and not child.name.startswith(".")]
    jobs = _merge_failures(path, [load_job(folder) for folder in folders])
    if not jobs:
        raise SweepError(f"{path} is not a multirun folder: no job folder in it (a job folder has .hydra/, "
                         f"status.json or evaluation/); for a single run use its evaluation/ tables")
    jobs.sort(key=lambda job: natural_key(job.name))
    return Sweep(path=path, jobs=tuple(jobs))


def natural_key(name: str) -> tuple:
    """Sort key with the digits of a name in number order ("2" < "10", "run_2" < "run_10")."""
    return tuple((0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part)

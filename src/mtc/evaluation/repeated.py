"""Repeated evaluation over point-sampling seeds: the paper's "evaluated 5 times" protocol.

Every SUN RGB-D evaluation samples 20,000 points per scene at random, so its figures move from
run to run; the paper evaluates each model 5 times with different seeds and reports the mean
(Sec. 4.1 and the supplementary, following Group-Free 3D). :func:`evaluate_repeated` runs a
caller-supplied ``evaluate_once(seed) -> {metric: value}`` for each seed and reports the mean and
the standard deviation of every metric; :func:`summarize_runs` does the same for runs obtained
otherwise (e.g. 5 trainings x 5 evaluations).

The standard deviation is the sample one (``ddof=1``, the spread an extra run would show) by
default; with a single run it is NaN. NaN values (a class without ground truth) propagate to the
mean of that metric.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

__all__ = ["RepeatedResult", "evaluate_repeated", "summarize_runs", "PAPER_EVALUATION_SEEDS"]

PAPER_EVALUATION_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)


@dataclass(frozen=True)
class RepeatedResult:
    """Mean and standard deviation of every metric over repeated runs.

    Attributes:
        seeds: the seed (or run label) of each run, in order.
        runs: each run's metrics.
        mean, std: per metric name.
        ddof: the delta degrees of freedom of ``std``.
    """

    seeds: tuple
    runs: tuple[dict[str, float], ...]
    mean: dict[str, float]
    std: dict[str, float]
    ddof: int = 1

    def format(self, key: str, scale: float = 100.0, decimals: int = 1) -> str:
        """``"64.1 ± 0.3"`` (values x ``scale``); just the mean when std is NaN (one run)."""
        mean, std = self.mean[key] * scale, self.std[key] * scale
        if math.isnan(std):
            return f"{mean:.{decimals}f}"
        return f"{mean:.{decimals}f} ± {std:.{decimals}f}"

    def to_dict(self) -> dict:
        """Strict-JSON-ready: ``{"seeds", "ddof", "mean", "std", "runs"}``, a NaN (a class without
        ground truth, the std of one run) as None -- JSON has no NaN, and jq or a browser refuse
        Python's bare ``NaN`` (:func:`mtc.report.sweep.read_metrics` reads None back as NaN)."""
        def value(number: float) -> float | None:
            return None if math.isnan(number) else number

        def values(metrics: Mapping[str, float]) -> dict[str, float | None]:
            return {key: value(number) for key, number in metrics.items()}

        return {"seeds": list(self.seeds), "ddof": self.ddof, "mean": values(self.mean),
                "std": values(self.std), "runs": [values(run) for run in self.runs]}


def _as_float(value, where: str) -> float:
    if isinstance(value, torch.Tensor):
        if value.numel() != 1:
            raise ValueError(f"{where} must be a number, got a tensor of shape {tuple(value.shape)}")
        return float(value.item())
    if isinstance(value, np.ndarray) and value.size == 1:
        return float(value.reshape(()))
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    raise ValueError(f"{where} must be a number, got {type(value).__name__}")


def summarize_runs(runs: Sequence[Mapping[str, float]], seeds: Sequence | None = None,
                   ddof: int = 1) -> RepeatedResult:
    """Mean and std of every metric over ``runs`` (all runs must report the same metric names)."""
    if len(runs) == 0:
        raise ValueError("summarize_runs needs at least one run")
    seeds = tuple(range(len(runs))) if seeds is None else tuple(seeds)
    if len(seeds) != len(runs):
        raise ValueError(f"{len(seeds)} seeds for {len(runs)} runs")
    clean = []
    keys = None
    for seed, run in zip(seeds, runs):
        if not isinstance(run, Mapping):
            raise ValueError(f"run of seed {seed!r} must be a dict of metrics, got {type(run).__name__}")
        values = {str(key): _as_float(value, f"metric {key!r} of the run with seed {seed!r}")
                  for key, value in run.items()}
        if keys is None:
            keys = list(values)
        elif set(values) != set(keys):
            missing, extra = sorted(set(keys) - set(values)), sorted(set(values) - set(keys))
            raise ValueError(f"the run with seed {seed!r} reports different metrics than the first: "
                             f"missing {missing}, extra {extra}")
        clean.append(values)
    table = np.array([[run[key] for key in keys] for run in clean], dtype=np.float64)  # (runs, metrics)
    mean = table.mean(0)
    if len(clean) > ddof:
        std = table.std(0, ddof=ddof)
    else:
        std = np.full(len(keys), np.nan)
    return RepeatedResult(seeds=seeds, runs=tuple(clean), mean=dict(zip(keys, mean.tolist())),
                          std=dict(zip(keys, std.tolist())), ddof=ddof)


def evaluate_repeated(evaluate_once: Callable[[int], Mapping[str, float]],
                      seeds: Sequence[int] = PAPER_EVALUATION_SEEDS, ddof: int = 1) -> RepeatedResult:
    """Run ``evaluate_once(seed)`` for every seed (default 0..4, the paper's 5 evaluations) and
    summarise: mean and std of every metric it returns.

    ``evaluate_once`` owns the randomness: it should draw its point sampling from the seed it is
    given (e.g. ``torch.Generator().manual_seed(seed)`` for the dataset's sampler). It returns a
    flat ``{name: number}`` dict, e.g. :meth:`DetectionResult.to_flat_dict`; numbers may be 0-d
    tensors. Seeds must be distinct.
    """
    seeds = tuple(seeds)
    if not seeds:
        raise ValueError("evaluate_repeated needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"evaluate_repeated seeds must be distinct, got {seeds}")
    runs = []
    for seed in seeds:
        result = evaluate_once(seed)
        if not isinstance(result, Mapping):
            raise ValueError(f"evaluate_once({seed!r}) must return a dict of metrics, got {type(result).__name__}")
        runs.append(result)
    return summarize_runs(runs, seeds, ddof)

"""How each job of a run or a sweep ended, and which jobs a sweep is made of.

Every ``mtc-train`` run writes ``<output_dir>/status.json`` (atomically, so that a reader never sees
half a file), and only on the global rank 0 of a multi-process run:

* ``{"status": "running", "started": "<ISO time>", "machine": {...}}`` when the run starts;
* ``{"status": "completed", "started", "machine", "seconds", "headline": {...}}`` when it ends;
* ``{"status": "failed", "started", "machine", "seconds", "error": "<type>: <message>", "traceback": "..."}``
  when it raises -- the exception then goes on up, unchanged. A run refused by its checks before
  it began (one of the ``refusals`` error types, or an interrupt, before :meth:`JobRecord.began`)
  in a folder with an earlier run's status.json puts that file back instead: a refused resume of
  a completed run left it saying "failed". Any other error is recorded.

``machine`` is what ran it (:func:`mtc.engine.machine.describe_machine`: CPU model, family and clock,
cores, torch and its threads, the GPU), so that a run's timing can be compared with another's.

In a multirun, Hydra's basic launcher catches a job's exception, runs the remaining jobs, and at the
end raises the first failure (the command exits 1 with "Error executing job with overrides: [...]").
:class:`SweepFailures`, a Hydra callback (``hydra.callbacks`` in conf/train.yaml), logs each failed
job as it ends, naming its number, overrides and folder, and keeps ``<sweep dir>/failures.json``: the
failed jobs so far, as ``[{"job", "overrides", "output_dir", "error"}]``. It also puts a
:class:`SweepJobFailed` in the place of the job's exception, so that the sweep ends with one line
naming the job, its error and failures.json, not the job's chained traceback. (Under a parallel launcher,
submitit, the per-job ``status.json`` files are the record to trust: two jobs failing at the same
moment can each rewrite failures.json without the other.)

:func:`list_jobs` lists the jobs ``mtc-train -m OVERRIDES`` would run, without running them.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from hydra.errors import CompactHydraException
from hydra.experimental.callback import Callback

from ..io import atomic_write_text

log = logging.getLogger(__name__)

STATUS_FILE = "status.json"
FAILURES_FILE = "failures.json"


def global_rank() -> int:
    """This process's global rank: Lightning's, set by a fit (from the environment before any)."""
    from pytorch_lightning.utilities import rank_zero_only

    return int(getattr(rank_zero_only, "rank", 0) or 0)


def _is_global_zero() -> bool:
    return global_rank() == 0


def write_status(output_dir: str | Path, status: dict[str, Any]) -> Path | None:
    """Write ``<output_dir>/status.json`` atomically (global rank 0 only; other ranks return None)."""
    if not _is_global_zero():
        return None
    return atomic_write_text(Path(output_dir) / STATUS_FILE, json.dumps(status, indent=2, sort_keys=True))


def read_status(output_dir: str | Path) -> dict[str, Any]:
    """The status of the run in ``output_dir``; a clear error naming the file if it is missing or corrupt."""
    path = Path(output_dir) / STATUS_FILE
    try:
        status = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{path}: no status file (the run never started here)") from error
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from error
    if not isinstance(status, dict) or "status" not in status:
        raise ValueError(f"{path}: not a run status (no 'status' key)")
    return status


class JobRecord(dict):
    """What the body of :func:`job_status` adds to the completed status (``record["headline"]``),
    and whether the run has begun (:meth:`began`): until then a failure is a refusal of its checks,
    which leaves an earlier run's status.json as it was."""

    def __init__(self) -> None:
        super().__init__()
        self.has_begun = False

    def began(self) -> None:
        """The checks passed: from here on the run writes into its folder, and a failure is recorded."""
        self.has_begun = True


@contextlib.contextmanager
def job_status(output_dir: str | Path, *, refusals: tuple[type[BaseException], ...] = (),
               **fixed: Any) -> Iterator[JobRecord]:
    """``with job_status(dir, machine={...}) as record: ...; record["headline"] = {...}`` -- status.json
    says running while the body runs, then completed (with what the body put in ``record``) or failed;
    every version of it holds the ``fixed`` fields (what ran it, known from the start). A body that
    calls ``record.began()`` after its checks keeps an earlier status.json when a check refuses
    (raises one of ``refusals``) or the run is interrupted before that."""
    started_at = datetime.now(timezone.utc).isoformat(timespec="seconds")
    start = time.monotonic()
    path = Path(output_dir) / STATUS_FILE
    earlier = path.read_text(encoding="utf-8") if _is_global_zero() and path.is_file() else None
    write_status(output_dir, {"status": "running", "started": started_at, **fixed})
    record = JobRecord()
    try:
        yield record
    except BaseException as error:  # KeyboardInterrupt too: the status must not stay "running"
        if earlier is not None and not record.has_begun and isinstance(error, (*refusals, KeyboardInterrupt)):
            atomic_write_text(path, earlier)
        else:
            write_status(output_dir, {"status": "failed", "started": started_at, **fixed,
                                      "seconds": round(time.monotonic() - start, 3),
                                      "error": f"{type(error).__name__}: {error}",
                                      "traceback": traceback.format_exc()})
        raise
    write_status(output_dir, {"status": "completed", "started": started_at, **fixed,
                              "seconds": round(time.monotonic() - start, 3), **record})


class SweepJobFailed(CompactHydraException):
    """A failed sweep job's exception as Hydra's sweeper raises it at the end: printed as its message."""


class SweepFailures(Callback):
    """Log every failed multirun job when it ends and list it in ``<sweep dir>/failures.json``."""

    def on_job_end(self, config, job_return, **kwargs: Any) -> None:
        from hydra.core.utils import JobStatus
        from hydra.types import RunMode

        if job_return.status != JobStatus.FAILED or config.hydra.mode != RunMode.MULTIRUN:
            return
        error = job_return._return_value  # the exception; .return_value would re-raise it
        output_dir = str(config.hydra.runtime.output_dir)
        entry = {"job": int(config.hydra.job.num), "overrides": list(job_return.overrides or []),
                 "output_dir": output_dir, "error": f"{type(error).__name__}: {error}"}
        path = Path(config.hydra.sweep.dir) / FAILURES_FILE
        failures = [f for f in self._read(path) if f.get("job") != entry["job"]] + [entry]
        atomic_write_text(path, json.dumps(sorted(failures, key=lambda f: f["job"]), indent=2))
        log.error("job #%d (%s) failed: %s -- the sweep goes on; %s, %s",
                  entry["job"], " ".join(entry["overrides"]), entry["error"], Path(output_dir) / STATUS_FILE, path)
        log.error("failed jobs so far: %s", ", ".join(f"#{f['job']}" for f in failures))
        # Hydra's sweeper raises the first failed job's exception once every job has run, and printed
        # its chained traceback under the jobs' output; a compact one is printed as one line (the
        # traceback is in the job's status.json; with the basic launcher HYDRA_FULL_ERROR=1 still
        # shows the chain, while a submitit job's exception comes back pickled, without its cause).
        status_file = Path(output_dir) / STATUS_FILE
        where = f" (its traceback: {status_file})" if status_file.is_file() else ""
        compact = SweepJobFailed(f"mtc-train: the sweep's job #{entry['job']} failed: {entry['error']}{where}; "
                                 f"every failed job is listed in {path}")
        compact.__cause__ = error
        job_return.return_value = compact

    @staticmethod
    def _read(path: Path) -> list[dict]:
        if not path.is_file():
            return []
        try:
            failures = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            log.warning("%s is not valid JSON; starting it again", path)
            return []
        return failures if isinstance(failures, list) else []


def list_jobs(overrides: list[str], config_module: str = "mtc.conf", config_name: str = "train") -> list[list[str]]:
    """The jobs ``mtc-train -m *overrides`` runs with Hydra's basic sweeper, each as its override list
    (``hydra.*`` overrides left out, as in the job's .hydra/overrides.yaml), in launch order: the
    composed ``hydra.sweeper.params`` (presets, protocol) followed by the command-line overrides,
    where a command-line key replaces the same key of the config -- the
    expansion :meth:`BasicSweeper.sweep` does, with its own code. Nothing is run or written.

    The configuration is composed with the non-sweep overrides (a sweep over a group whose options
    set different ``hydra.sweeper.params``, e.g. ``experiment=a,b``, is not supported here)."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    fixed = [o.input_line for o in parsed if not o.is_sweep_override()]
    task = [o.input_line for o in parsed if not o.is_hydra_override()]  # hydra.* overrides are not a job's
    with initialize_config_module(config_module=config_module, version_base="1.3"):
        cfg = compose(config_name, overrides=fixed, return_hydra_config=True)
        return expand_sweep(cfg.hydra.sweeper.get("params"), task, GlobalHydra.instance().config_loader())


def expand_sweep(sweeper_params, task_overrides: list[str], config_loader=None) -> list[list[str]]:
    """Every job's override list, as :meth:`BasicSweeper.sweep` expands them: ``hydra.sweeper.params``
    (a mapping of key to values) first, then the command line's overrides, where a key of the
    command line replaces the same key of the params; HydraException for a sweep that is not a
    list of values (an interval), or a ``glob(...)`` of a group without ``config_loader``."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    params = [f"{key}={value}" for key, value in (sweeper_params or {}).items()]
    overrides = OverridesParser.create(config_loader=config_loader).parse_overrides(params + list(task_overrides))
    return [list(job) for batch in BasicSweeper.split_arguments(overrides, max_batch_size=None) for job in batch]

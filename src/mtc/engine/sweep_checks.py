"""Checks of a multirun before any job is launched (two Hydra callbacks).

:class:`SweepPreflight`: every job's settings, checked as the job itself would check them before
training (:func:`mtc.engine.preflight.check_settings`), so that a value a constructor refuses in job 7
stops the sweep at its start, not after jobs 0-6 have trained; and no two jobs may share a run
folder. Files are not read: a job's checkpoint or data may be written by the jobs before it.

:class:`ResourceSweeps`: Hydra composes the launcher's settings once, from the configuration
without the sweep's overrides, and hydra-submitit-launcher submits every job of a sweep as one SLURM
array of one shape. So ``conf/hydra/launcher/slurm.yaml``'s ``gpus_per_node: ${trainer.devices}`` and
``nodes: ${trainer.num_nodes}`` take the values of the unswept configuration for every job: a sweep
``trainer.devices=1,4`` asked SLURM for one GPU for both jobs, and the 4-GPU job failed once it had
queued and started, when Lightning found one task where it expected four. This callback composes
every job's configuration, as the sweeper is about to, and refuses the sweep when it is submitted
if a job's ``trainer.num_nodes`` / ``trainer.devices`` differ from the unswept ones -- whatever set
them: the keys themselves, the ``trainer`` group, or a preset (``experiment=a,b``). A sweep the
basic sweeper cannot expand (an interval, another sweeper's syntax) is checked by its keys alone.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

from ..cli.values import override_key
from .job_status import expand_sweep

# The settings that the SLURM launcher's request is made of, and the groups that set them.
RESOURCE_KEYS = ("trainer.devices", "trainer.num_nodes", "trainer")
SLURM_LAUNCHER = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
# The launchers whose jobs run on this machine: Hydra's basic one (one by one) and submitit's local one.
LOCAL_LAUNCHERS = ("hydra._internal.core_plugins.basic_launcher.BasicLauncher",
                   "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher")


def swept_keys(command_line: list[str], sweeper_params: dict | None) -> list[str]:
    """The keys (or groups) a multirun sweeps over: the command line's sweep overrides
    (``a=1,2``, ``a=range(1,3)``, ``a=choice(...)``) and those of ``hydra.sweeper.params``."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    overrides = parser.parse_overrides(list(command_line))
    overrides += parser.parse_overrides([f"{key}={value}" for key, value in (sweeper_params or {}).items()])
    return [override.key_or_group for override in overrides if override.is_sweep_override()]


def resource_sweep_problem(launcher_target: str | None, swept: list[str]) -> str | None:
    """Why this sweep cannot run with this launcher, judged by the swept keys alone (None: it can)."""
    if launcher_target != SLURM_LAUNCHER:
        return None
    resources = sorted({key for key in swept if key in RESOURCE_KEYS})
    if not resources:
        return None
    return (f"a sweep over {', '.join(resources)} with hydra/launcher=slurm: {_ONE_REQUEST}")


_ONE_REQUEST = ("the launcher asks SLURM for the same nodes and GPUs for every job of a sweep (Hydra resolves "
                "hydra.launcher once, without the sweep), so the jobs with other counts would fail once started; "
                "run one sweep per device count (mtc-train -m hydra/launcher=slurm trainer.devices=4 ...)")


def sweep_jobs(command_line: list[str], sweeper_params: dict | None, config_loader=None) -> list[list[str]] | None:
    """Every job's overrides, expanded as Hydra's basic sweeper does (:func:`expand_sweep`; the
    loader expands ``glob(...)`` over a group's options); None when a sweep is not a list of values
    (an interval, another sweeper's)."""
    from hydra.errors import HydraException

    try:
        return expand_sweep(sweeper_params, command_line, config_loader)
    except HydraException:
        return None


def resources(config) -> dict[str, Any]:
    """What the SLURM request is made of: the configuration's ``trainer.num_nodes`` and ``trainer.devices``."""
    from omegaconf import OmegaConf

    return {key: OmegaConf.select(config, key, default=None, throw_on_resolution_failure=True)
            for key in ("trainer.num_nodes", "trainer.devices")}


def _interpolated_resources(config) -> bool:
    from omegaconf import OmegaConf

    trainer = OmegaConf.select(config, "trainer")
    return trainer is not None and any(OmegaConf.is_interpolation(trainer, key) for key in ("num_nodes", "devices"))


def value_keys(config, swept: list[str], groups: set[str]) -> set[str]:
    """The swept keys that set a value outside ``trainer`` (``seed``, ``recipe.optimizer.lr``), not a
    group (``experiment``, ``painter/backbone``): they change a job's node or device count only
    through an interpolation, which :func:`mismatched_job_problem` looks for."""
    if _interpolated_resources(config):
        return set()

    def sets_a_value(key: str) -> bool:
        if key == "trainer" or key.startswith("trainer.") or "/" in key or "@" in key:
            return False
        return "." in key or key not in groups

    return {key for key in swept if sets_a_value(key)}


def job_name(number: int, overrides: list[str], swept: list[str], numbered: bool = True) -> str:
    """How a refusal names a job: its number as Hydra gives it (unless shuffle(...) orders the jobs
    anew) and its swept overrides, ``job 2 of the sweep (data.num_points=-5 seed=0)``."""
    # A package is not part of the swept key: +experiment/rows/table1@_global_=3d2d3d sweeps experiment/rows/table1.
    varied = [override for override in overrides if override_key(override).partition("@")[0] in swept]
    which = f"job {number} of the sweep" if numbered else "a job of the sweep"
    return f"{which} ({' '.join(varied)})" if varied else which


def mismatched_job_problem(config, jobs: list[list[str]], swept: list[str], loader,
                           numbered: bool = True) -> str | None:
    """The first job (0-based, as Hydra numbers them) whose node or device count differs from the
    unswept configuration's, which the launcher asks for every job (None: none differs, or a job
    does not compose: the sweeper refuses that one in its own words).

    Jobs that differ only in :func:`value_keys` are composed once (Hydra takes ~0.3-0.6 s a
    composition, and ``seed=0,1,2`` triples a sweep), unless their node or device count is an
    interpolation that such a value could feed. ``loader``: Hydra's config loader of the run."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        requested = resources(config)
    except OmegaConfBaseException:
        return None  # the launcher cannot resolve its request either, and says so
    values = value_keys(config, swept, set(loader.list_groups("")))
    composed: set[tuple[str, ...]] = set()
    for number, overrides in enumerate(jobs):
        kind = tuple(override for override in overrides if override_key(override) not in values)
        if kind in composed:
            continue
        name = job_name(number, overrides, swept, numbered)
        try:
            job_config = loader.load_sweep_config(config, list(overrides))
        except HydraException:
            return None
        try:
            job = resources(job_config)
        except OmegaConfBaseException as error:
            return (f"{name}: its trainer.num_nodes / trainer.devices do not resolve "
                    f"({str(error).splitlines()[0]}), so it cannot be checked against the SLURM request")
        if not _interpolated_resources(job_config):
            composed.add(kind)
        if job != requested:
            def said(resources_of: dict) -> str:
                return " ".join(f"{key}={value}" for key, value in resources_of.items())

            return (f"{name} runs on {said(job)}, but with hydra/launcher=slurm every job asks for "
                    f"{said(requested)}: {_ONE_REQUEST}")
    return None


class ResourceSweeps(Callback):
    """Refuses, before anything is submitted, a SLURM multirun whose jobs need other node or GPU
    counts than the one request the launcher makes for all of them."""

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        launcher = config.hydra.launcher.get("_target_")
        if launcher != SLURM_LAUNCHER:
            return
        plan = SweepPlan.of(config)
        if plan.jobs is None:
            problem = resource_sweep_problem(launcher, plan.swept)
        else:
            problem = mismatched_job_problem(config, plan.jobs, plan.swept, plan.loader, numbered=plan.numbered)
        refuse(problem)


@dataclass(frozen=True)
class SweepPlan:
    """What a multirun is about to run: every job's overrides (None: not a list of values, which the
    sweeper expands as it draws), the swept keys, Hydra's config loader, and whether the jobs' numbers
    are Hydra's (shuffle(...) orders the jobs anew in each expansion)."""

    jobs: list[list[str]] | None
    swept: list[str]
    loader: Any
    numbered: bool

    @classmethod
    def of(cls, config) -> SweepPlan:
        from hydra.core.global_hydra import GlobalHydra
        from omegaconf import OmegaConf
        from omegaconf.errors import OmegaConfBaseException

        loader = GlobalHydra.instance().config_loader()
        # As the sweeper reads them: the command line unresolved (an override may hold ${...} for the
        # job to resolve), the params resolved (Hydra instantiates the sweeper from them).
        command_line = OmegaConf.to_container(config.hydra.overrides.task, resolve=False)
        try:
            params = config.hydra.sweeper.get("params")
            params = None if params is None else OmegaConf.to_container(params, resolve=True)
        except OmegaConfBaseException:  # the sweeper cannot resolve them either, and says so
            return cls(None, swept_keys(command_line, None), loader, True)
        shuffled = any("shuffle(" in str(item) for item in [*command_line, *(params or {}).values()])
        return cls(sweep_jobs(command_line, params, loader), swept_keys(command_line, params), loader, not shuffled)


def refuse(problem: str | None) -> None:
    """Stop the multirun with ``problem`` (exit 2), if there is one. Hydra turns a callback's
    exception into a warning and goes on: only an exit stops the sweep."""
    if problem:
        print(f"mtc-train: error: {problem}", file=sys.stderr)
        raise SystemExit(2)


# A seed changes no setting's validity: jobs that differ only in it are checked once.
UNCHECKED_KEYS = ("seed",)


def job_settings_problem(config, jobs: list[list[str]], swept: list[str], loader, numbered: bool = True) -> str | None:
    """The first job (0-based, as Hydra numbers them) whose settings a run's own checks refuse
    before it trains (:func:`mtc.engine.preflight.check_settings`: ``data.num_points=-5``,
    ``proposer.postprocess.nms_iou=1.5``), or that writes into the run folder of a job before it
    (:func:`shared_folder_problem`), in words naming the job; None when none would, or when a job
    does not compose (Hydra's sweeper composes every job before it launches one, and refuses that
    one in its own words). Such a job used to fail only when its turn came, after the jobs before it
    had trained."""
    import copy

    from hydra.core.hydra_config import HydraConfig
    from hydra.errors import HydraException
    from omegaconf import OmegaConf, open_dict, read_write
    from omegaconf.errors import OmegaConfBaseException

    from ..data.errors import DataError
    from .build import ConfigError
    from .preflight import check_settings

    # Submitted jobs run on other machines: what this one has installed (open3d) is not theirs.
    on_this_machine = config.hydra.launcher.get("_target_") in LOCAL_LAUNCHERS

    # Resolved once before any job is composed: load_sweep_config copies the multirun's resolver cache
    # into each job, so that hydra.sweep.dir's ${now:...} is one time for all jobs, as the launcher's
    # sweep folder is (resolved per job, two jobs sharing a folder across a second's tick looked apart).
    OmegaConf.select(config, "hydra.sweep.dir")
    checked: set[tuple[str, ...]] = set()  # the kinds of job whose settings were checked
    folders: dict[str, str] = {}  # run folder -> the job that writes into it
    for number, overrides in enumerate(jobs):
        kind = tuple(override for override in overrides if override_key(override) not in UNCHECKED_KEYS)
        name = job_name(number, overrides, swept, numbered)
        # Every job composed, seed siblings too: its folder may follow its overrides in ways only the
        # composition knows (hydra.sweep.subdir=${hydra.job.override_dirname}).
        try:
            job_config = loader.load_sweep_config(config, list(overrides))
        except (HydraException, OmegaConfBaseException):
            return None  # the sweeper composes every job before launching any, and refuses this one itself
        # The job as the launcher and hydra.core.utils.run_job make it: numbered, its folder set, Hydra's
        # configuration the job's (for ${hydra:...} in its settings), its task without the hydra node.
        hydra_config = HydraConfig.instance()
        previous = hydra_config.cfg
        try:
            with open_dict(job_config):
                job_config.hydra.job.id = number
                job_config.hydra.job.num = number
            hydra_config.set_config(job_config)
            output_dir = Path(str(OmegaConf.select(job_config, "hydra.sweep.dir"))) / str(
                OmegaConf.select(job_config, "hydra.sweep.subdir"))
            with read_write(job_config.hydra.runtime), open_dict(job_config.hydra.runtime):
                job_config.hydra.runtime.output_dir = str(output_dir.absolute())
            hydra_config.set_config(job_config)
            task = copy.deepcopy(job_config)
            with read_write(task), open_dict(task):
                del task["hydra"]
            problem = shared_folder_problem(task, name, folders)
            if problem:
                return problem
            if kind not in checked:
                checked.add(kind)
                check_settings(task, on_this_machine)
        except (ConfigError, DataError, ValueError) as error:
            return f"{name}: {error}"
        finally:
            hydra_config.cfg = previous
    return None


def shared_folder_problem(task, name: str, folders: dict[str, str]) -> str | None:
    """Why the job ``name`` may not write into its run folder (None: it may), recording the folder in
    ``folders`` ({folder: the job writing into it}). Jobs sharing one folder -- a fixed
    ``paths.output_dir=...`` or ``hydra.sweep.subdir=...`` on a sweep's command line -- each trained
    over the checkpoints of the job before, and the sweep kept the last job's results only."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        folder = OmegaConf.select(task, "paths.output_dir", default=None, throw_on_resolution_failure=True)
    except OmegaConfBaseException:
        return None  # the job cannot resolve it either, and says so when it starts
    if folder is None:
        return None
    folder = os.path.abspath(str(folder))  # normalised too
    if folder in folders:
        return (f"{name} writes into {folder}, as {folders[folder]} does: each job of a sweep needs a run folder of "
                "its own (leave paths.output_dir and hydra.sweep.subdir out, and every job writes into "
                "hydra.sweep.dir/<its number>)")
    folders[folder] = name
    return None


class SweepPreflight(Callback):
    """Refuses, before any job is launched, a multirun one of whose jobs would fail on its settings
    or write into another job's run folder (:func:`job_settings_problem`); a job's files
    (``<stage>.ckpt``, the data) are its own to check."""

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        plan = SweepPlan.of(config)
        if plan.jobs is not None:  # else the sweeper composes each job as it draws it
            refuse(job_settings_problem(config, plan.jobs, plan.swept, plan.loader, numbered=plan.numbered))

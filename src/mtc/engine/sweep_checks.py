"""Checks of a multirun before any job is launched (a Hydra callback).

Hydra composes the launcher's settings once, from the configuration without the sweep's overrides,
and hydra-submitit-launcher submits every job of a sweep as one SLURM array of one shape. So
``conf/hydra/launcher/slurm.yaml``'s ``gpus_per_node: ${trainer.devices}`` and
``nodes: ${trainer.num_nodes}`` take the values of the unswept configuration for every job: a sweep
``trainer.devices=1,4`` asked SLURM for one GPU for both jobs, and the 4-GPU job failed once it had
queued and started, when Lightning found one task where it expected four. This callback composes
every job's configuration, as the sweeper is about to, and refuses the sweep when it is submitted
if a job's ``trainer.num_nodes`` / ``trainer.devices`` differ from the unswept ones -- whatever set
them: the keys themselves, the ``trainer`` group, or a preset (``experiment=a,b``). A sweep the
basic sweeper cannot expand (an interval, another sweeper's syntax) is checked by its keys alone.
"""

from __future__ import annotations

import sys
from typing import Any

from hydra.experimental.callback import Callback

from ..cli.values import override_key
from .job_status import expand_sweep

# The settings that the SLURM launcher's request is made of, and the groups that set them.
RESOURCE_KEYS = ("trainer.devices", "trainer.num_nodes", "trainer")
SLURM_LAUNCHER = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"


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


def sweep_jobs(command_line: list[str], sweeper_params: dict | None) -> list[list[str]] | None:
    """Every job's overrides, expanded as Hydra's basic sweeper does (:func:`expand_sweep`); None when
    a sweep is not a list of values (an interval, another sweeper's)."""
    from hydra.errors import HydraException

    try:
        return expand_sweep(sweeper_params, command_line)
    except HydraException:
        return None


def resources(config) -> dict[str, Any]:
    """What the SLURM request is made of: the configuration's ``trainer.num_nodes`` and ``trainer.devices``."""
    from omegaconf import OmegaConf

    return {key: OmegaConf.select(config, key, default=None) for key in ("trainer.num_nodes", "trainer.devices")}


def mismatched_job_problem(config, jobs: list[list[str]], swept: list[str]) -> str | None:
    """The first job (0-based, as Hydra numbers them) whose node or device count differs from the
    unswept configuration's, which the launcher asks for every job (None: none differs)."""
    from hydra.core.global_hydra import GlobalHydra

    loader = GlobalHydra.instance().config_loader()
    requested = resources(config)
    for number, overrides in enumerate(jobs):
        try:
            job = resources(loader.load_sweep_config(config, list(overrides)))
        except Exception:  # noqa: BLE001 -- the sweeper refuses a job that does not compose, in its own words
            return None
        if job != requested:
            varied = [override for override in overrides if override_key(override) in swept]

            def said(values: dict) -> str:
                return " ".join(f"{key}={value}" for key, value in values.items())

            return (f"job {number} of the sweep ({' '.join(varied)}) runs on {said(job)}, but with "
                    f"hydra/launcher=slurm every job asks for {said(requested)}: {_ONE_REQUEST}")
    return None


class ResourceSweeps(Callback):
    """Refuses, before anything is submitted, a SLURM multirun whose jobs need other node or GPU
    counts than the one request the launcher makes for all of them."""

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        hydra = config.hydra
        launcher = hydra.launcher.get("_target_")
        if launcher != SLURM_LAUNCHER:
            return
        command_line, params = list(hydra.overrides.task), hydra.sweeper.get("params")
        swept = swept_keys(command_line, params)
        jobs = sweep_jobs(command_line, params)
        if jobs is None:
            problem = resource_sweep_problem(launcher, swept)
        else:
            problem = mismatched_job_problem(config, jobs, swept)
        if problem:
            # Hydra turns a callback's exception into a warning and goes on: only an exit stops the sweep.
            print(f"mtc-train: error: {problem}", file=sys.stderr)
            raise SystemExit(2)

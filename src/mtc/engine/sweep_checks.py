"""Checks of a multirun before any job is launched (a Hydra callback).

Hydra composes the launcher's settings once, from the configuration without the sweep's overrides,
and hydra-submitit-launcher submits every job of a sweep as one SLURM array of one shape. So
``conf/hydra/launcher/slurm.yaml``'s ``gpus_per_node: ${trainer.devices}`` and
``nodes: ${trainer.num_nodes}`` take the values of the unswept configuration for every job: a sweep
``trainer.devices=1,4`` asked SLURM for one GPU for both jobs, and the 4-GPU job failed once it had
queued and started, when Lightning found one task where it expected four. This callback refuses such
a sweep when it is submitted. A sweep over presets that set other device counts (``experiment=a,b``)
is not seen here; Lightning still refuses each mismatched job when it starts.
"""

from __future__ import annotations

import sys
from typing import Any

from hydra.experimental.callback import Callback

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
    """Why this sweep cannot run with this launcher (None: it can)."""
    if launcher_target != SLURM_LAUNCHER:
        return None
    resources = sorted({key for key in swept if key in RESOURCE_KEYS})
    if not resources:
        return None
    return (f"a sweep over {', '.join(resources)} with hydra/launcher=slurm: the launcher asks SLURM for the same "
            "nodes and GPUs for every job of a sweep (Hydra resolves hydra.launcher once, without the sweep), so "
            "the jobs with other counts would fail once started; run one sweep per device count "
            "(mtc-train -m hydra/launcher=slurm trainer.devices=4 ...)")


class ResourceSweeps(Callback):
    """Refuses, before anything is submitted, a multirun that sweeps the SLURM request's settings."""

    def on_multirun_start(self, config, **kwargs: Any) -> None:
        hydra = config.hydra
        problem = resource_sweep_problem(hydra.launcher.get("_target_"),
                                         swept_keys(hydra.overrides.task, hydra.sweeper.get("params")))
        if problem:
            # Hydra turns a callback's exception into a warning and goes on: only an exit stops the sweep.
            print(f"mtc-train: error: {problem}", file=sys.stderr)
            raise SystemExit(2)

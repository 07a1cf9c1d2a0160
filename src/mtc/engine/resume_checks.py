"""What a run checks of the checkpoint it resumes from (``ckpt_path``), before anything runs.

``ckpt_path=last`` is Lightning's newest ``last*.ckpt`` of the checkpoint folders; a fit resumes the
optimiser and the learning-rate schedule stored there whatever the configuration says, and loads every
weight into the configured networks. So a resume with other stages, other networks or another recipe
is refused here, naming the keys, instead of failing inside the fit (or silently not applying the
recipe); a fresh fit into a folder of earlier checkpoints is refused too, and ``ckpt_path=last`` with
no checkpoint to resume says that the training starts afresh. Lightning's SLURM requeue checkpoint
(``ckpt_path=hpc``, and what a requeued SLURM job's fit without ``ckpt_path`` resumes by itself) is
checked the same way. The resumed state itself (random streams, data position) is
:mod:`mtc.engine.resume`'s.
"""

from __future__ import annotations

import contextlib
import os
import re
import warnings
from pathlib import Path
from typing import NamedTuple

from omegaconf import DictConfig, OmegaConf

from ..data.errors import first_few
from .build import STAGE_GROUPS, ConfigError, checkpoint_callback_configs, weight_shapes
from .checkpoint import CheckpointError, read_checkpoint

LIGHTNING_CHECKPOINT_NAMES = ("registry",)  # ckpt_path values Lightning resolves alone (registry:<name>:<version>)
# Lightning's SLURM requeue checkpoints, hpc_ckpt_<N>.ckpt in trainer.default_root_dir (its
# _CheckpointConnector.hpc_save_path): the highest N is what ckpt_path=hpc resumes, and what a
# SLURM job's fit without ckpt_path resumes by itself.
HPC_CHECKPOINT_PREFIX = "hpc_ckpt_"
# What Lightning restores from a checkpoint on resume, whatever the configuration says (recipe.*):
# the optimiser's hyperparameters, and the scheduler's state with its milestones and base LRs.
RESTORED_RECIPE_KEYS = ("optimizer", "weight_decay", "scheduler")


def checkpoint_folders(cfg: DictConfig) -> list[Path] | None:
    """The folders of the configured checkpoint callbacks, where Lightning's ``ckpt_path=last`` looks
    for a ``last*.ckpt``; None where one is not a local folder known before the fit (no ``dirpath``:
    Lightning picks it at setup; a URL), and [] without a checkpoint callback."""
    folders = set()
    for callback in checkpoint_callback_configs(cfg):
        dirpath = callback.get("dirpath")
        if not dirpath or "://" in str(dirpath):
            return None
        folders.add(Path(str(dirpath)))
    return sorted(folders)


def resume_folders(cfg: DictConfig) -> list[Path]:
    """The checkpoint folders, or the run's ``checkpoints/`` where they are not known before the fit."""
    folders = checkpoint_folders(cfg)
    return [Path(cfg.paths.output_dir) / "checkpoints"] if folders is None else folders


def newest_last_checkpoint(cfg: DictConfig) -> Path | None:
    """What ``ckpt_path=last`` resumes from, as Lightning picks it: the newest ``last*.ckpt`` of the
    checkpoint folders (:func:`resume_folders`)."""
    candidates = [path for folder in resume_folders(cfg) for path in folder.glob("last*.ckpt")]
    return max(candidates, key=lambda path: path.stat().st_mtime) if candidates else None


def fresh_start_warning(cfg: DictConfig) -> str | None:
    """What to say of ``ckpt_path=last`` where the checkpoint folders hold no ``last*.ckpt``:
    Lightning would start from scratch, in words that advise ``ModelCheckpoint(save_last=True)``
    (which every mtc run has). A warning, not an error: SLURM's requeue idiom passes
    ``ckpt_path=last`` to a job's first start too. None where Lightning finds one, or where the
    folders are not known before the fit (its own warning then stands). A painted cascade's Painter
    run has folders of its own."""
    folders = checkpoint_folders(cfg)
    if str(cfg.get("ckpt_path")) != "last" or not folders or newest_last_checkpoint(cfg) is not None:
        return None
    return (f"ckpt_path=last: {', '.join(map(str, folders))} holds no last.ckpt, so this run's training starts "
            f"from scratch (resume a run with hydra.run.dir=<its folder>)")


@contextlib.contextmanager
def resume_in_place_quiet(cfg: DictConfig, resumed: Path | None):
    """Lightning warns at every fit whose checkpoint folder is not empty. A resume from a checkpoint
    of that very folder (``ckpt_path=last``, or its file named) is what the folder is kept for, so
    there, and only for this fit, the warning is muted; a resume from elsewhere into a folder of
    other checkpoints keeps it."""
    if resumed is None or resumed.resolve().parent not in {folder.resolve() for folder in resume_folders(cfg)}:
        yield
        return
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"Checkpoint directory .* exists and is not empty")
        yield


def newest_hpc_checkpoint(cfg: DictConfig) -> Path | None:
    """The SLURM requeue checkpoint Lightning would resume in the run's ``trainer.default_root_dir``
    (the working folder where unset, as Lightning's default), or None: none there, or a remote
    folder. Found as Lightning finds it: every name that contains ``hpc_ckpt_`` counts, by the
    digits after it (``_CheckpointConnector.__max_ckpt_version_in_folder``), and the fit loads
    ``hpc_ckpt_<highest>.ckpt``; a ConfigError naming the stray file where that is not the file
    named so (a ``.tmp`` leftover of a killed save counted as version 3729)."""
    root = Path(cfg.get("trainer", {}).get("default_root_dir") or os.getcwd())
    if "://" in str(root) or not root.is_dir():
        return None
    versions: dict[int, Path] = {}
    for path in root.iterdir():
        if HPC_CHECKPOINT_PREFIX in path.name:
            digits = re.sub("[^0-9]", "", path.name.split(HPC_CHECKPOINT_PREFIX)[-1])
            versions.setdefault(int(digits) if digits else -1, path)
    if not versions:
        return None
    if -1 in versions:
        raise ConfigError(f"{versions[-1]}: Lightning reads every name with {HPC_CHECKPOINT_PREFIX} in it as a SLURM "
                          f"requeue checkpoint's and fails on this one, which has no version number; move it out "
                          f"of {root} (trainer.default_root_dir)")
    newest = max(versions)
    resumed = root / f"{HPC_CHECKPOINT_PREFIX}{newest}.ckpt"
    if not resumed.is_file():
        raise ConfigError(f"{versions[newest]}: Lightning counts this file as SLURM requeue checkpoint version "
                          f"{newest} and would resume {resumed.name}, which is not there; move it out of "
                          f"{root} (trainer.default_root_dir)")
    return resumed


def slurm_requeue_checkpoint(cfg: DictConfig) -> Path | None:
    """What a fit without ``ckpt_path`` resumes by itself: in a SLURM job, Lightning takes the newest
    requeue checkpoint (:func:`newest_hpc_checkpoint`) -- the job Lightning's auto-requeue
    restarted after a preemption or time-out signal; None elsewhere."""
    from lightning_fabric.plugins.environments import SLURMEnvironment

    return newest_hpc_checkpoint(cfg) if cfg.get("ckpt_path") is None and SLURMEnvironment.detect() else None


def check_resume_checkpoint(cfg: DictConfig) -> Path | None:
    """``ckpt_path``, before anything is trained: a file that exists, or ``last`` (where there is no
    ``last*.ckpt``, :func:`fresh_start_warning` says so), or ``hpc`` (Lightning's SLURM requeue
    checkpoint, which must exist), or a name Lightning resolves alone (``registry...``). Returns
    the file the fit resumes from -- for ``last`` the newest ``last*.ckpt`` of the checkpoint
    folders, Lightning's pick (:func:`newest_last_checkpoint`); without ``ckpt_path`` in a SLURM
    job, the requeue checkpoint Lightning resumes by itself (:func:`slurm_requeue_checkpoint`) --
    or None (a fresh start, a registry name, or a Painter of the folder to resume)."""
    ckpt_path = cfg.get("ckpt_path")
    if ckpt_path is None:
        return slurm_requeue_checkpoint(cfg)
    if str(ckpt_path).split(":", 1)[0] in LIGHTNING_CHECKPOINT_NAMES:
        return None
    if str(ckpt_path) == "last":
        return newest_last_checkpoint(cfg)
    if str(ckpt_path) == "hpc":
        found = newest_hpc_checkpoint(cfg)
        if found is None:
            raise ConfigError(f"ckpt_path=hpc: {cfg.trainer.get('default_root_dir') or os.getcwd()} (trainer."
                              "default_root_dir) holds no hpc_ckpt_<N>.ckpt, Lightning's SLURM requeue checkpoint "
                              "(ckpt_path=last resumes the run's own last.ckpt)")
        return found
    if not Path(ckpt_path).is_file():
        raise ConfigError(f"ckpt_path={ckpt_path}: no such checkpoint file (ckpt_path=last with "
                          "hydra.run.dir=<run folder> resumes a run)")
    return Path(ckpt_path)


def resume_named(cfg: DictConfig, checkpoint: Path, shown: object | None = None) -> str:
    """How a refusal names the resume: ``ckpt_path=<shown>`` (default: its configured value), or,
    without one, the SLURM requeue checkpoint Lightning resumes by itself."""
    if cfg.get("ckpt_path") is None:
        return f"the SLURM requeue checkpoint {checkpoint} (which a SLURM job's fit without ckpt_path resumes)"
    return f"ckpt_path={cfg.ckpt_path if shown is None else shown}"


def check_no_earlier_run(run_dir: Path) -> None:
    """A fresh fit into a run folder that holds checkpoints (``hydra.run.dir`` of an earlier run)
    would replace its last.ckpt, config.yaml and evaluation without a word, and leave its other
    checkpoints beside the new ones: refused, naming the ways on."""
    found = sorted((run_dir / "checkpoints").glob("*.ckpt")) if (run_dir / "checkpoints").is_dir() else []
    if found:
        raise ConfigError(f"{run_dir} holds an earlier run's checkpoints ({found[0].name}"
                          f"{f' and {len(found) - 1} more' if len(found) > 1 else ''}): resume it with "
                          "ckpt_path=last, or train into another folder (leave hydra.run.dir out for a new "
                          "one, or delete this one)")


class Resumed(NamedTuple):
    """What the checks read of the checkpoint a fit resumes from (:func:`read_resumed`)."""

    config: DictConfig                    # the stored configuration
    shapes: dict[str, tuple[int, ...]]    # {weight name: shape}
    data_position: dict | None            # DataPosition's state (mtc.engine.resume), None without one


def read_resumed(checkpoint: Path) -> Resumed:
    """The checkpoint a fit resumes from, read once; ConfigError naming the file where it cannot be read."""
    try:
        content = read_checkpoint(checkpoint)
    except CheckpointError as error:
        raise ConfigError(f"ckpt_path: {error}") from error
    position = (content.get("callbacks") or {}).get("DataPosition")
    return Resumed(OmegaConf.create(content["mtc_config"]),
                   {name: tuple(value.shape) for name, value in content["state_dict"].items()},
                   position if isinstance(position, dict) else None)


def _leaves(node, prefix: str) -> dict[str, object]:
    if not isinstance(node, dict):
        return {prefix: node}
    return {key: value for name, child in node.items() for key, value in _leaves(child, f"{prefix}.{name}").items()}


def check_resumed_cascade(cfg: DictConfig, stored: DictConfig, checkpoint: Path) -> None:
    """A resumed fit loads every weight of its checkpoint into the configured cascade: one of other
    stages failed inside the fit, after the data and any Painter were prepared, with PyTorch's
    list of missing keys. ConfigError naming both cascades, before anything runs."""
    now, then = list(cfg.cascade.stages), list((stored.get("cascade") or {}).get("stages") or [])
    if then and now != then:
        raise ConfigError(f"{resume_named(cfg, checkpoint, checkpoint)}: it holds cascade "
                          f"{stored.cascade.get('name', '?')} (stages {then}), not the configured cascade "
                          f"{cfg.cascade.get('name', '?')} (stages {now}); resume it with its own cascade, or start "
                          f"the stages from it with <stage>.ckpt=... instead")


def check_resumed_weights(cfg: DictConfig, stored: DictConfig, stored_shapes: dict[str, tuple[int, ...]],
                          checkpoint: Path) -> None:
    """The same stages with other settings -- ``proposer=votenet`` on the resume of a votenet_small
    run, a preset left off the command line -- failed inside the fit, after the data and any Painter
    were prepared, with PyTorch's size mismatches. ConfigError naming a weight that differs and the
    stage settings that differ, before anything runs."""
    configured = weight_shapes(cfg)
    changed = sorted(name for name in configured.keys() | stored_shapes.keys()
                     if configured.get(name) != stored_shapes.get(name))
    if not changed:
        return

    def said(shape) -> str:
        return "absent" if shape is None else f"({', '.join(map(str, shape))})"

    def leaves(config, group: str) -> dict[str, object]:
        node = config.get(group)
        return {} if node is None else _leaves(OmegaConf.to_container(node, resolve=True), group)

    settings = []
    for group in (name for name in cfg.cascade.stages if name in STAGE_GROUPS):
        now, then = leaves(cfg, group), leaves(stored, group)
        settings += [f"{key}={now.get(key)} (the checkpoint's: {then.get(key)})"
                     for key in sorted(now.keys() | then.keys()) if now.get(key) != then.get(key)]
    example = changed[0]
    raise ConfigError(
        f"{resume_named(cfg, checkpoint)}: the weights in {checkpoint} do not fit the configured networks "
        f"({len(changed)} differ, e.g. {example}: {said(stored_shapes.get(example))} in the checkpoint, "
        f"{said(configured.get(example))} as configured)"
        + (f"; the stage settings that differ: {first_few(settings, 3, '; ')}" if settings else "")
        + "; resume with the run's own settings (its config.yaml), or start a new run from its weights "
          "(<stage>.ckpt=PATH)")


def check_resumed_recipe(cfg: DictConfig, stored: DictConfig, checkpoint: Path) -> None:
    """A resumed fit takes the optimiser's hyperparameters and the scheduler's state (milestones,
    base LRs) from its checkpoint, whatever the configuration says: a recipe changed for the resume
    would be recorded in config.yaml and the new checkpoint, and never applied. ConfigError naming
    every such key (a key only one side has is not compared: a recipe option newer than the run)."""
    def leaves(config) -> dict[str, object]:
        recipe = OmegaConf.to_container(config.get("recipe") or OmegaConf.create(), resolve=True)
        return {key: value for part in RESTORED_RECIPE_KEYS if part in recipe
                for key, value in _leaves(recipe[part], f"recipe.{part}").items()}

    now, then = leaves(cfg), leaves(stored)
    changed = [f"{key}={now[key]} (the checkpoint's: {then[key]})"
               for key in now if key in then and now[key] != then[key]]
    if changed:
        raise ConfigError(f"{resume_named(cfg, checkpoint)}: a resumed run continues the optimizer and learning-rate "
                          f"schedule stored in {checkpoint}, so {', '.join(changed)} would not take effect; resume "
                          "with the checkpoint's values, or start a new run from its weights (<stage>.ckpt=PATH)")

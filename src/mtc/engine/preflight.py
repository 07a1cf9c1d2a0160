"""What ``mtc-train`` checks of a run before it trains, and what it warns of.

Every refusal here stops a run in seconds with a :class:`~mtc.engine.build.ConfigError` in the
configuration's words, rather than as a library's error minutes or hours into the fit: the
evaluation's and the figures' settings, every constructor of the data module and the stages (a
painted cascade's before its Painter trains), its Painter runs', the batch sizes the networks need,
the validation batches DDP needs. :func:`check_settings` is what a sweep asks of each of its jobs
before it launches any (:mod:`mtc.engine.sweep_checks`). The warnings are for settings that run but
are likely not what was meant (a CPU recipe on real data, the paper's recipe on another batch).
:func:`with_absolute_paths` is the one change made to the settings first, for the checks and the run
alike.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

from ..models.deeplab import ASPP
from .build import (INIT_CHECKPOINT_KEY, STAGE_GROUPS, ConfigError, build_datamodule, build_model,
                    with_stand_in_paint)
from .evaluate import check_evaluation_settings
from .figures import figure_writer_problem
from .pointpainting import (CROSS_FIT_RUNS, FOLD_RUN_PREFIX, PAINTER_RUN, cross_fit_folds, needs_painting,
                            painter_run_config)
from .variants import check_variants


PATH_KEYS = ("data.root", "data.painter_cache_dir", "data.point_cache_dir",
             *(f"{group}.{INIT_CHECKPOINT_KEY}" for group in STAGE_GROUPS))


def with_absolute_paths(cfg: DictConfig) -> DictConfig:
    """``cfg`` with its data and ``<stage>.ckpt`` paths made absolute, as config.yaml and the
    checkpoint store them: a relative ``data.root=mini`` stopped mtc-eval run from another folder."""
    changed = {key: os.path.abspath(value) for key in PATH_KEYS
               if isinstance(value := OmegaConf.select(cfg, key), str) and not os.path.isabs(value)}
    if not changed:
        return cfg
    cfg = copy.deepcopy(cfg)
    with open_dict(cfg):
        for key, value in changed.items():
            OmegaConf.update(cfg, key, value)
    return cfg


# The recipes of the synthetic rooms on a CPU budget (conf/recipe), which also halve the image size.
CPU_RECIPES = ("laptop", "synthetic_small")


def cpu_recipe_warning(cfg: DictConfig) -> str | None:
    """What to say of a CPU recipe on real data (``mtc-train data=sunrgbd`` without a preset): the
    default recipe trains 9 epochs on images at a short side of ~120 pixels, its budget for the
    synthetic rooms. None otherwise."""
    recipe = str((cfg.get("recipe") or {}).get("name"))
    if recipe not in CPU_RECIPES or str(cfg.data.get("_target_", "")).endswith("SyntheticDataModule"):
        return None
    augmentation = cfg.data.get("augmentation") or {}
    default = " (the default)" if recipe == "laptop" else ""
    return (f"recipe={recipe}{default} is the synthetic rooms' CPU budget: {cfg.trainer.max_epochs} epochs, "
            f"training images at a short side in {list(augmentation.get('short_side_range', []))}, evaluation at "
            f"{cfg.data.get('eval_short_side')}; on real SUN RGB-D the paper's recipe is recipe=paper, or a preset "
            "experiment=sunrgbd_paper_* (docs/sunrgbd.md)")


PAPER_BATCH = 8  # scenes per optimiser step (supplement), the batch recipe=paper's learning rate is for


def paper_batch_warning(cfg: DictConfig, world_size: int) -> str | None:
    """What to say where the paper's recipe steps on another batch than the paper's 8 scenes: under
    DDP data.batch_size is each process's, so trainer=ddp (2 GPUs) stepped on 16 at the same rate.
    Gradient accumulation counts (``trainer.accumulate_grad_batches``: 4 scenes twice on a small
    GPU step on the paper's 8)."""
    if str((cfg.get("recipe") or {}).get("name")) != "paper":
        return None
    per_process = int(cfg.data.batch_size)
    accumulated = int(cfg.trainer.get("accumulate_grad_batches") or 1)
    per_step = world_size * accumulated
    if per_process * per_step == PAPER_BATCH:
        return None
    keep = (f"data.batch_size={PAPER_BATCH // per_step} keeps it" if PAPER_BATCH % per_step == 0 else
            f"no data.batch_size gives {PAPER_BATCH} over {world_size} processes"
            + (f" x {accumulated} accumulated batches" if accumulated > 1 else ""))
    return (f"recipe=paper: each optimiser step takes {world_size} process(es) x data.batch_size={per_process}"
            + (f" x trainer.accumulate_grad_batches={accumulated}" if accumulated > 1 else "")
            + f" = {per_step * per_process} scenes, the paper {PAPER_BATCH} at the same learning rate ({keep}; "
            "under DDP the batch size is each process's)")


def check_evaluation(cfg: DictConfig, on_this_machine: bool = True) -> None:
    """Before anything is trained: the evaluation's and the figures' settings, and (``on_this_machine``:
    the run is on this machine, not submitted to another) open3d where the figures' PLY needs it
    (not every machine has it)."""
    try:
        check_evaluation_settings(cfg)
    except ValueError as error:
        raise ConfigError(str(error)) from error
    viz = cfg.get("viz") or {}
    problem = (on_this_machine and cfg.get("evaluate", True)
               and figure_writer_problem(viz.get("num_scenes", 0), viz.get("ply", True)))
    if problem:
        raise ConfigError(problem)


def check_cascade_builds(cfg: DictConfig) -> None:
    """The data module and the stages, built once and dropped: before a painted cascade's Painter
    trains (otherwise they are first built after it, minutes to hours on, and a value a constructor
    refuses, ``proposer.postprocess.nms_iou=1.5``, would stop the run only then), and for each job of
    a sweep before the first is launched (:func:`check_settings`). A painted cascade's input widths
    follow from the painted channels, which only the painting gives: the Painter's classes stand in
    where they are not set (the widths do not decide whether a setting is valid)."""
    build_datamodule(cfg)
    check_training_batch_size(cfg, build_model(with_stand_in_paint(cfg), load_init_weights=False))


def check_settings(cfg: DictConfig, on_this_machine: bool = True) -> None:
    """What a run checks of its settings before it trains, short of reading a file: the variants, the
    evaluation and figures, every constructor of the data module and the stages, and the same of a
    painted cascade's Painter runs. A sweep runs it on each job before launching any
    (:class:`mtc.engine.sweep_checks.SweepPreflight`; ``on_this_machine=False`` where the jobs run
    elsewhere, so that this machine's open3d is not asked); ConfigError, or the constructor's ValueError."""
    cfg = with_absolute_paths(cfg)
    check_variants(cfg)
    check_evaluation(cfg, on_this_machine)
    check_cascade_builds(cfg)
    if needs_painting(cfg):
        check_painter_runs(cfg, on_this_machine)


def check_painter_runs(cfg: DictConfig, on_this_machine: bool = True) -> None:
    """:func:`check_settings` of a painted cascade's Painter runs; a refusal is named as theirs."""
    for painter_run in painter_run_configs(cfg):
        try:
            check_settings(painter_run, on_this_machine)
        except ValueError as error:  # ConfigError too: the Painter's run, not the cascade's own keys
            raise ConfigError(f"the Painter's run (the cascade's settings with painter_run's over them): "
                              f"{error}") from error


def painter_run_configs(cfg: DictConfig) -> list[DictConfig]:
    """The configurations of the Painter runs a painted cascade trains before its own fit (what
    :func:`mtc.engine.train.train_painter` is given): the Painter's, unless ``painter.ckpt`` names
    one, and with ``painter.cross_fit_folds`` the first fold's (the folds differ only in the fold
    left out)."""
    output_dir = Path(cfg.paths.output_dir)
    runs = [] if cfg.painter.get("ckpt") else [painter_run_config(cfg, output_dir / PAINTER_RUN)]
    folds = cross_fit_folds(cfg)
    if folds:
        runs.append(painter_run_config(cfg, output_dir / CROSS_FIT_RUNS / f"{FOLD_RUN_PREFIX}0",
                                       held_out_fold={"index": 0, "folds": folds}))
    for run in runs:
        with open_dict(run):
            run.eval.variants = {}  # as train_painter: the cascade's variants are not its Painter's
    return runs


def check_training_batch_size(cfg: DictConfig, model) -> None:
    """A training batch of one image cannot train the BatchNorm of DeepLabV3+'s image pooling (it
    normalises a 1x1 map, one value per channel): said before the fit, in the config's words, rather
    than as PyTorch's ValueError at the first step. (A last batch of one is dropped by the data module.)"""
    batch_size = cfg.get("data", {}).get("batch_size")
    if batch_size is None or int(batch_size) != 1:
        return
    stages = [name for name, stage in model.stages.items() if any(isinstance(m, ASPP) for m in stage.modules())]
    if stages:
        raise ConfigError(f"data.batch_size=1: {' and '.join(stages)} trains a DeepLabV3+, whose image-pooling "
                          "BatchNorm needs at least 2 images per training batch; use data.batch_size>=2 "
                          "(a cascade without 2D stages, e.g. cascade=3d3d, trains with 1)")


def check_validation_shards(cfg: DictConfig, world_size: int) -> None:
    """Under DDP every rank needs a validation batch (the validation sampler shards whole batches):
    a rank without one failed at the first validation, after the training before it, and the switch
    Lightning's message suggests cannot be passed. Said before the fit, in the config's words."""
    if world_size <= 1 or cfg.trainer.get("limit_val_batches") == 0:
        return
    from ..data.datamodule import evaluation_batch_size
    from ..data.sunrgbd import SUNRGBDReader

    data = cfg.data
    split_file = Path(data.root) / "val_data_idx.txt"
    if split_file.is_file():
        scenes = len(SUNRGBDReader(data.root, data.get("label_version", "v2")).scene_ids("val"))
    elif data.get("synthesize"):
        from ..data.synthetic_datamodule import SYNTHESIS_DEFAULTS

        scenes = int(data.synthesize.get("val", SYNTHESIS_DEFAULTS["val"]))
    else:
        return  # the DataModule says what is missing
    batch_size = evaluation_batch_size(data.batch_size, data.get("eval_batch_size"))
    batches = -(-scenes // batch_size)
    if batches < world_size:
        largest = -(-scenes // (world_size - 1)) - 1   # the largest size that still makes world_size batches
        remedy = (f"use data.eval_batch_size<={largest}" if largest >= 1 else
                  f"use at most {scenes} processes, or more validation scenes")
        raise ConfigError(f"the {scenes} validation scenes make {batches} batch(es) of data.eval_batch_size="
                          f"{batch_size}, fewer than the {world_size} DDP processes (trainer.devices x "
                          f"trainer.num_nodes), and every process needs one: {remedy}")

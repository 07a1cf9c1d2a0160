"""``mtc-train``'s body: build everything from the composed configuration, fit, evaluate, report.

After the base evaluation, each of ``eval.variants`` (name -> override strings) is evaluated on the
same trained weights, the model rebuilt from its stored configuration with the overrides applied --
what ``mtc-eval CKPT key=value`` does -- into ``evaluation/variants/<name>/`` (the report and
``overrides.json``). Inference-time ablations (points per RoI, recursions, test-time fusion) are
variants, not retrainings. The variants are checked before training, so that a bad override fails
in seconds, not after the fit.

The run's ``status.json`` (:mod:`mtc.engine.job_status`) says running / completed (with the headline
figures of the base evaluation and of every variant) / failed.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import shutil
import time
from pathlib import Path

import pytorch_lightning as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from ..cli.values import override_key
from ..data.errors import DataError
from ..io import atomic_write_text
from ..models.deeplab import ASPP
from .build import (INIT_CHECKPOINT_KEY, STAGE_GROUPS, ConfigError, build_datamodule, build_model, build_trainer,
                    weight_shapes, with_stand_in_paint)
from .checkpoint import CheckpointError, config_from_checkpoint, model_with_weights
from .resume_checks import (check_no_earlier_run, check_resume_checkpoint, check_resumed_cascade, check_resumed_recipe,
                            check_resumed_weights, fresh_start_warning, read_resumed, resume_in_place_quiet,
                            resume_named, slurm_requeue_checkpoint)
from .evaluate import TRAIN_SPLIT_EVALUATION, check_evaluation_settings, evaluate_model, headline, write_pictures
from .figures import cascade_painter, figure_writer_problem, write_cascade_figures
from .job_status import JobRecord, job_status
from .logging import finish_loggers, log_pictures
from .machine import describe_machine
from .pointpainting import (CROSS_FIT_RUNS, FOLD_RUN_PREFIX, PAINTER_RUN, cross_fit_folds, needs_painting,
                            paint_of_resumed_run, painter_run_config, prepare_painted_data, with_painted_channels)
from .resume import check_resumed_epoch_end, check_resumed_training_order
from .report import print_config, print_run_summary, report_model_evaluation

VARIANTS_DIR = "variants"

log = logging.getLogger(__name__)


def train(cfg: DictConfig, summary: bool = True, refuse_earlier_run: bool = True) -> float | None:
    """Train the configured cascade; returns what a sweep optimises (3D mAP, or the last 2D stage's
    mIoU for a 2D-only cascade), if evaluated. A painted cascade without a painter cache trains and
    runs its Painter first (:mod:`mtc.engine.pointpainting`). ``summary``: end with where the run
    landed and how to evaluate it again (rank 0, evaluated runs). ``refuse_earlier_run``: without
    ``ckpt_path``, refuse a run folder that holds checkpoints (:func:`check_no_earlier_run`); mtc-train
    asks it of a single run, not of a sweep's jobs (whose refused folders would keep their old
    results under the rerun's overrides) nor of a Painter's sub-run."""
    started = time.monotonic()
    # Not a SLURM job that Lightning requeued with its command line unchanged: its fit resumes.
    if refuse_earlier_run and cfg.get("ckpt_path") is None and slurm_requeue_checkpoint(cfg) is None:
        check_no_earlier_run(Path(cfg.paths.output_dir))  # before status.json is written over the run's
    with job_status(cfg.paths.output_dir, refusals=(ConfigError, CheckpointError, DataError),
                    machine=describe_machine()) as status:
        status["headline"] = fit_and_evaluate(cfg, status)
    base = {k: v for k, v in status["headline"].items() if k != VARIANTS_DIR}
    if summary and base:
        print_run_summary(Path(cfg.paths.output_dir), time.monotonic() - started)
    return next(iter(base.values()), None)


def fit_and_evaluate(cfg: DictConfig, record: JobRecord | None = None) -> dict:
    """The run itself; returns its headline figures: ``{name: mean}`` of the base evaluation and
    ``{"variants": {variant: {name: mean}}}`` (empty when not evaluated or not global rank 0).
    ``record``: the run's status (:func:`mtc.engine.job_status.job_status`), told when the checks
    that refuse a run before it writes anything (the variants, the evaluation, the resume, the
    batch sizes; a painted cascade's, before its Painter runs) have passed."""
    cfg = with_absolute_paths(cfg)
    variants = check_variants(cfg)
    resumed = check_resume_checkpoint(cfg)
    check_evaluation(cfg)
    if resumed is not None:
        stored, stored_shapes, data_position = read_resumed(resumed)
        check_resumed_cascade(cfg, stored, resumed)
        check_resumed_recipe(cfg, stored, resumed)
        cfg = paint_of_resumed_run(cfg, stored, resumed)
        # with the cache's channel count, which the stages' widths follow (a named cache's, from its meta.json)
        check_resumed_weights(with_painted_channels(cfg), stored, stored_shapes, resumed)
    if needs_painting(cfg):
        check_cascade_builds(cfg)
        check_painter_runs(cfg)  # a fold's Painter trains after the first Painter
        if record is not None:
            record.began()  # a Painter's run writes into the run's folder
        cfg = prepare_painted_data(cfg, train_painter)
    cfg = with_painted_channels(cfg)
    print_config(cfg)
    pl.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    datamodule = build_datamodule(cfg)
    # A resumed run's checkpoint brings every weight: its <stage>.ckpt and pretrained files are not
    # read again (they may be gone since).
    model = build_model(cfg, load_init_weights=resumed is None)
    check_training_batch_size(cfg, model)
    trainer = build_trainer(cfg)
    check_validation_shards(cfg, trainer.world_size)
    if resumed is not None:
        check_resumed_training_order(data_position, trainer.world_size, datamodule, resume_named(cfg, resumed))
        check_resumed_epoch_end(data_position, trainer.max_steps, resume_named(cfg, resumed))
    # After the last refusal before the fit: a refused resume leaves the run's config.yaml and
    # status.json as they were.
    if record is not None:
        record.began()
    atomic_write_text(output_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    fresh_start = fresh_start_warning(cfg)
    for warning in (fresh_start, cpu_recipe_warning(cfg), paper_batch_warning(cfg, trainer.world_size)):
        if warning and trainer.is_global_zero:  # under the configuration's print (above it, it scrolled away)
            log.warning(warning)
    for logger in trainer.loggers:
        logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))
    try:
        with cpu_threads_kept(), resume_in_place_quiet(cfg, resumed):
            # A fresh start is one (Lightning's own words for it advise ModelCheckpoint(save_last=True)).
            trainer.fit(model, datamodule=datamodule, ckpt_path=None if fresh_start else cfg.get("ckpt_path"))
        save_final_last_checkpoint(trainer)
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            # Rank 0 evaluates alone: the metrics' sync must not wait for ranks that have returned,
            # and the evaluation sampler yields every scene once the group is gone.
            torch.distributed.destroy_process_group()
        figures = evaluate_trained(cfg, model, datamodule, trainer, variants)
    except BaseException:
        finish_loggers(trainer.loggers, exit_code=1)  # a failed job shows as failed in wandb
        raise
    finish_loggers(trainer.loggers)
    return figures


@contextlib.contextmanager
def cpu_threads_kept():
    """Gives the process back the CPU threads it had before a DDP fit. Lightning splits a machine's
    threads between its processes (``torch.set_num_threads`` and ``OMP_NUM_THREADS``, unless set)
    and leaves them so: rank 0 then evaluated alone on its share (one of two threads on a 2-core
    CPU, its boxes off mtc-eval's by an ulp), and a painted cascade's fit found the Painter's split
    already made."""
    threads, omp = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        if omp is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = omp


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


def save_final_last_checkpoint(trainer: pl.Trainer) -> None:
    """``last.ckpt`` holds the weights the run ends with. Lightning's ModelCheckpoint writes it when
    it checkpoints (validation ends, every N steps) and at the end of training only when it never
    did before: with validation every 3 epochs, ``trainer.max_epochs=20`` left epoch 18's weights
    there, which mtc-eval and the Painter's painting then used instead of the evaluated ones.
    Called on every rank: global rank 0, which writes the checkpoints, reads the file and
    broadcasts what it found, since ``save_checkpoint`` is a collective that every rank must join."""
    for callback in trainer.checkpoint_callbacks:
        if not getattr(callback, "save_last", False) or not callback.dirpath:
            continue
        path = Path(callback.dirpath) / f"{callback.CHECKPOINT_NAME_LAST}{callback.FILE_EXTENSION}"
        saved_step = None
        if trainer.is_global_zero and path.is_file():
            saved_step = torch.load(path, map_location="cpu", weights_only=True, mmap=True).get("global_step")
        saved_step = trainer.strategy.broadcast(saved_step)
        if saved_step != trainer.global_step:
            log.info("saving %s at step %d (it held step %s)", path, trainer.global_step, saved_step)
            # The whole state, as ModelCheckpoint writes it. Said outright, since Lightning otherwise
            # logs "`weights_only` was not set, defaulting to `False`", which reads like an unsafe load.
            trainer.save_checkpoint(path, weights_only=False)
        return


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
    :func:`train_painter` is given): the Painter's, unless ``painter.ckpt`` names one, and with
    ``painter.cross_fit_folds`` the first fold's (the folds differ only in the fold left out)."""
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


def evaluate_trained(cfg: DictConfig, model, datamodule, trainer, variants: dict[str, list[str]]) -> dict:
    """The paper's evaluation of the fitted model, its pictures (also sent to the loggers that take
    images) and the variants; the headline figures (empty when not evaluated or not global rank 0)."""
    if not cfg.get("evaluate", True) or not trainer.is_global_zero:
        return {}
    output_dir = Path(cfg.paths.output_dir)
    # A resumed fit's evaluation is of new weights: the files of the one before (a variant since
    # dropped, detections no longer kept, the training split's table) stood beside its own as if of them.
    shutil.rmtree(output_dir / "evaluation", ignore_errors=True)
    # In float32, as mtc-eval's: a "-true" precision (bf16-true, 16-true) leaves the weights in its
    # dtype, and the evaluation of float32 batches failed after the whole training.
    model.float()
    device = trainer.strategy.root_device
    result = evaluate_model(model, datamodule, seeds=list(cfg.eval.seeds), device=device,
                            iou_thresholds=cfg.eval.get("iou_thresholds"),
                            keep_detections=cfg.eval.get("detections", True))
    report_model_evaluation(model, result, output_dir / "evaluation", title=f"cascade {cfg.cascade.name}")
    if cfg.eval.get("train_split", False):
        evaluate_training_split(cfg, model, datamodule, output_dir / "evaluation" / TRAIN_SPLIT_EVALUATION, device)
    pictures = write_pictures(model, datamodule, output_dir / "evaluation" / "pictures", cfg.eval.get("pictures", 0),
                              device=device)
    drawn = write_cascade_figures(model, datamodule, output_dir / "evaluation" / "figures", cfg.viz.num_scenes,
                                  device=device, score_threshold=cfg.viz.score_threshold, painter=cascade_painter(cfg),
                                  operating_points=result.operating_points, ply=cfg.viz.get("ply", True))
    log_pictures(trainer.loggers, pictures, "pictures", step=trainer.global_step)
    log_pictures(trainer.loggers, [path for path in drawn if path.suffix == ".png"], "figures",
                 step=trainer.global_step)
    figure = headline(model, result)
    figures = dict([figure]) if figure else {}
    if variants:
        figures[VARIANTS_DIR] = {name: evaluate_variant(model, datamodule, name, overrides,
                                                        output_dir / "evaluation" / VARIANTS_DIR / name, device)
                                 for name, overrides in variants.items()}
    return figures


def evaluate_training_split(cfg: DictConfig, model, datamodule, folder: Path, device) -> None:
    """One pass (the first evaluation seed) over the training scenes, loaded as the validation scenes
    are, reported into ``folder``: what the model does on the data it was fitted to, the train side of
    Table 2's 2D gap. One pass, not one per seed: the training split is several times the validation
    split, and the gap it measures (tens of mIoU points in the paper) dwarfs one pass's spread."""
    result = evaluate_model(model, datamodule, seeds=list(cfg.eval.seeds)[:1], device=device, split="train",
                            iou_thresholds=cfg.eval.get("iou_thresholds"),
                            keep_detections=cfg.eval.get("detections", True))
    report_model_evaluation(model, result, folder, title=f"cascade {cfg.cascade.name}, training split")


def train_painter(cfg: DictConfig) -> float | None:
    """The Painter's own run inside a painted cascade's: the cascade's variants are not its own."""
    with open_dict(cfg):
        cfg.eval.variants = {}
    return train(cfg, summary=False, refuse_earlier_run=False)  # its parent run decided


def check_variants(cfg: DictConfig) -> dict[str, list[str]]:
    """``eval.variants`` as plain lists, after checking that every name is a folder name, every
    override applies to this run's configuration, and the run's weights will fit every variant's
    network (the same names and shapes: a variant changes inference settings only); a
    :class:`ConfigError` names the variant."""
    node = cfg.eval.get("variants")
    variants = {} if node is None else OmegaConf.to_container(node, resolve=True)
    stored = OmegaConf.to_container(cfg, resolve=True)
    for name, overrides in variants.items():
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise ConfigError(f"eval.variants: {name!r} is not a usable folder name for evaluation/variants/")
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise ConfigError(f"eval.variants.{name}: expected a list of key=value strings, got {overrides!r}")
        try:
            config_from_checkpoint({"mtc_config": stored}, overrides)
        except ConfigError as error:
            raise ConfigError(f"eval.variants.{name}: {error}") from error
    if variants:  # the trained weights must fit each variant's network, or it fails after the training
        shapes = weight_shapes(cfg)
        for name, overrides in variants.items():
            try:  # a constructor's refusal of a variant's value (refiner.eval_points_per_roi=0)
                variant = weight_shapes(config_from_checkpoint({"mtc_config": stored}, overrides))
            except ConfigError as error:
                raise ConfigError(f"eval.variants.{name}: {error}") from error
            changed = sorted(key for key in shapes.keys() | variant.keys() if shapes.get(key) != variant.get(key))
            if changed:
                raise ConfigError(f"eval.variants.{name}: {overrides} change the network's shape "
                                  f"({', '.join(changed[:3])}{', ...' if len(changed) > 3 else ''}), which only a "
                                  f"retraining can; a variant may only change inference settings")
    return variants


def rebuild_with_overrides(model, overrides: list[str]):
    """(a new model with ``model``'s weights, built from its stored configuration with ``overrides``
    applied; that configuration) -- :func:`mtc.engine.checkpoint.load_model` without the file."""
    cfg = config_from_checkpoint({"mtc_config": model.mtc_config}, overrides)
    try:
        return model_with_weights(cfg, model.state_dict(), f"overrides {overrides}"), cfg
    except CheckpointError as error:
        if "weights do not fit" not in str(error):  # not a shape: the weights themselves (NaN)
            raise ConfigError(f"eval.variants: {error}") from error
        raise ConfigError(f"{error}: they change the network's shape, which only a retraining can; a variant "
                          f"may only change inference settings") from error


def evaluate_variant(model, datamodule, name: str, overrides: list[str], folder: Path, device) -> dict:
    """Evaluate one of ``eval.variants`` on ``model``'s weights; write its report and overrides.json."""
    variant, cfg = rebuild_with_overrides(model, overrides)
    if any(override_key(o).startswith("data.") for o in overrides):  # the variant reads other data
        datamodule = build_datamodule(cfg)
        datamodule.prepare_data()
    result = evaluate_model(variant, datamodule, seeds=list(cfg.eval.seeds), device=device,
                            iou_thresholds=cfg.eval.get("iou_thresholds"),
                            keep_detections=cfg.eval.get("detections", True))
    report_model_evaluation(variant, result, folder, title=f"cascade {cfg.cascade.name}, variant {name}")
    atomic_write_text(folder / "overrides.json", json.dumps(overrides, indent=2))
    figure = headline(variant, result)
    return dict([figure]) if figure else {}

"""``mtc-train``'s body: build everything from the composed configuration, fit, evaluate, report.

Before anything is written the run passes its checks (:mod:`mtc.engine.preflight`, and the resume's,
:mod:`mtc.engine.resume_checks`); after the fit rank 0 evaluates the weights the run ended with, then
each of ``eval.variants`` on the same weights (:mod:`mtc.engine.variants`).

The run's ``status.json`` (:mod:`mtc.engine.job_status`) says running / completed (with the headline
figures of the base evaluation and of every variant) / failed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from pathlib import Path

import pytorch_lightning as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from ..data.errors import DataError
from ..io import atomic_write_text
from .build import ConfigError, build_datamodule, build_model, build_trainer
from .checkpoint import CheckpointError
from .evaluate import TRAIN_SPLIT_EVALUATION, evaluate_model, headline, write_pictures
from .figures import cascade_painter, write_cascade_figures
from .job_status import JobRecord, job_status
from .logging import finish_loggers, log_pictures
from .machine import describe_machine
from .pointpainting import needs_painting, paint_of_resumed_run, prepare_painted_data, with_painted_channels
from .preflight import (check_cascade_builds, check_evaluation, check_painter_runs, check_training_batch_size,
                        check_validation_shards, cpu_recipe_warning, paper_batch_warning, with_absolute_paths)
from .report import print_config, print_run_summary, report_model_evaluation
from .resume import check_resumed_epoch_end, check_resumed_training_order
from .resume_checks import (check_no_earlier_run, check_resume_checkpoint, check_resumed_cascade, check_resumed_recipe,
                            check_resumed_weights, fresh_start_warning, read_resumed, resume_in_place_quiet,
                            resume_named, slurm_requeue_checkpoint)
from .variants import VARIANTS_DIR, check_variants, evaluate_variant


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



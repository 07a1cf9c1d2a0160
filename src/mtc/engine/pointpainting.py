"""Training a painted cascade from scratch: Painter first, then paint, then the cascade (§3.5).

A cascade with ``cascade.painter: true`` (``2d3d2d3d``, ``2d3d_x3``) trains on points painted with a
2D-only network's class probabilities (supplement: "During training, 2D predictions from a baseline
2D-only ResNet18 DeepLabV3+ is used"). When the configuration names no painter cache
(``data.painter_cache_dir``), :func:`prepare_painted_data` makes one:

1. the Painter: ``painter.ckpt=PATH`` reuses a trained one; otherwise it is trained here as a
   ``cascade=2d`` run in ``<run>/painter/`` (checkpoints, logs, its mIoU table), with the cascade's
   data, recipe and trainer except for the keys ``painter_run`` replaces (e.g. ``painter_run:
   {trainer: {max_epochs: 10}}``: the Painter is one network, the cheaper half of a short budget);
2. its probabilities of the train and val splits are written to a painter cache
   (:func:`mtc.engine.paint.paint`): ``<run>/painter/painted`` for a Painter trained here; for
   ``painter.ckpt`` the folder ``mtc-paint`` uses, ``<data.root>/mtc_painter/<run>_<checkpoint>``, so
   runs that reuse a painter share its cache (scenes already painted are skipped; a cache painted by
   another checkpoint is refused, naming its folder);
3. the configuration is returned with ``data.painter_cache_dir`` / ``data.painter_channels`` set, and
   the cascade trains on the painted points.

**Cross-fitted painting** (``painter.cross_fit_folds=K``, K >= 2; not in the paper, whose recipe is
the default, null). The Painter's paint of its own training scenes is better than its paint of any
other scene, so the Proposer learns to trust paint more than test-time paint deserves (docs/results.md,
"The 2d3d2d3d rows"). With K folds (:mod:`mtc.data.folds`), K more Painters are trained, in
``<run>/painter_folds/fold<k>/``, each without fold k of the training split (``data.held_out_fold``);
fold k's training scenes are painted by the Painter that never saw them, and the val split by the
Painter of step 1, which every later use of the model (mtc-eval, new scenes) paints with. The cache is
``<run>/painter_folds/painted``. K more trainings, each on (K - 1) / K of the scenes.

**Resume.** ``mtc-train ... ckpt_path=last`` on a painted cascade's folder does not train its Painters
again: a Painter run of this folder that completed is reused, one that was killed is resumed from its
own last checkpoint. A fresh run into a folder that holds the cascade's checkpoints is refused
(:func:`mtc.engine.resume_checks.check_no_earlier_run`); one into a folder with only a Painter run (killed
before the cascade's first checkpoint) retrains the Painters and repaints its own cache from
scratch (an old Painter's maps never mix with a new one's). A resume from a checkpoint file
(``ckpt_path=<run>/checkpoints/last.ckpt``, into any folder) trains on the paint that checkpoint
was trained on, the cache its stored configuration names (:func:`paint_of_resumed_run`).

**DDP.** Every rank trains the Painters (each fit is a DDP fit of all ranks), but only global rank 0
removes and paints the cache; the others wait for its ``painted.json`` (the Painters' digests and the
channels), then go on to the cascade's fit. They used to paint too, while rank 0 deleted the folder
under them. While it paints, rank 0 rewrites a heartbeat beside the cache, and a waiting rank that
sees it stop for ``HEARTBEAT_TIMEOUT_SECONDS`` gives up (a rank 0 killed outright writes no marker).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import shutil
import threading
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, open_dict
from omegaconf.errors import ValidationError

from ..checks import is_whole_number
from .job_status import global_rank

log = logging.getLogger(__name__)

PAINTER_RUN = "painter"
CROSS_FIT_RUNS = "painter_folds"   # <run>/painter_folds/fold<k>/, and the cache painter_folds/painted
FOLD_RUN_PREFIX = "fold"           # <run>/painter_folds/fold<k>/: the Painter without fold k
PAINTED_DIR = "painted"
PAINTED_MARKER = "painted.json"    # in the cache: written by the painting rank once every map is there
MARKER_POLL_SECONDS = 2.0
# While rank 0 paints it rewrites a heartbeat beside the cache every HEARTBEAT_SECONDS; a waiting rank
# that sees no new beat for HEARTBEAT_TIMEOUT_SECONDS (by its own clock: nodes' clocks may differ)
# takes rank 0 for dead. Under srun the ranks are siblings, so a SIGKILLed rank 0 left them polling
# until the job's time limit.
HEARTBEAT_SECONDS = 30.0
HEARTBEAT_TIMEOUT_SECONDS = 600.0
CROSS_FIT_KEY = "cross_fit_folds"  # painter.cross_fit_folds


def needs_painting(cfg: DictConfig) -> bool:
    return bool(cfg.cascade.get("painter", False)) and not cfg.data.get("painter_cache_dir")


def with_painted_channels(cfg: DictConfig) -> DictConfig:
    """``cfg`` with ``data.painter_channels`` and ``data.painter_source`` read from the cache's
    meta.json where a cache is named without them. The Proposer's input width follows from the
    channels, which were taken as 0 (the fit then failed at its first batch, 'expects points with 4
    channels ... got 15'); the source is the paint the run trains on, so that a resume or mtc-eval
    refuses the folder once another Painter has painted it. Both are stored in the run's
    configuration."""
    data = cfg.data
    if not data.get("painter_cache_dir") or (data.get("painter_channels") is not None
                                             and data.get("painter_source") is not None):
        return cfg
    from ..data.painter_cache import PainterCache

    cache = PainterCache(data.painter_cache_dir, data.get("painter_channels"), data.get("painter_source"))
    log.info("data.painter_channels=%d, from %s", cache.num_channels, data.painter_cache_dir)
    cfg = copy.deepcopy(cfg)
    with open_dict(cfg):
        cfg.data.painter_channels = cache.num_channels
        cfg.data.painter_source = str(cache.meta["source"])
    return cfg


def paint_of_resumed_run(cfg: DictConfig, stored: DictConfig, checkpoint: Path) -> DictConfig:
    """``cfg`` resuming ``checkpoint`` (whose stored configuration is ``stored``) with the painter
    cache the checkpoint was trained on, when ``cfg`` would paint afresh: a new Painter's paint is not
    the paint the resumed Proposer learnt to read, and training it would cost a Painter's whole run.
    ConfigError when that cache is gone."""
    from ..data.painter_cache import META_FILE
    from .build import ConfigError
    from .resume_checks import resume_named

    cache = stored.get("data", {}).get("painter_cache_dir")
    if not cache:
        return cfg
    if not needs_painting(cfg):
        return _with_stored_paint_source(cfg, stored)
    if not (Path(cache) / META_FILE).is_file():
        raise ConfigError(f"{resume_named(cfg, checkpoint, checkpoint)}: its cascade was trained on the points "
                          f"painted in {cache}, which is gone; paint them again with its Painter (painter.ckpt=PATH) "
                          "or give the cache (data.painter_cache_dir=PATH)")
    log.info("resuming %s: its painter cache %s, not a new Painter", checkpoint, cache)
    resumed = _painted_config(cfg, cache, stored.data.get("painter_channels"), stored.get("painter", {}).get("ckpt"))
    with open_dict(resumed):
        resumed.data.painter_source = stored.data.get("painter_source")  # the paint it trained on
    return resumed


def _with_stored_paint_source(cfg: DictConfig, stored: DictConfig) -> DictConfig:
    """``cfg`` pinned to the paint its checkpoint trained on where it names that run's cache folder
    itself (``data.painter_cache_dir=<the run's cache> ckpt_path=...``) without a source of its own;
    another folder brings its own paint."""
    from ..data.painter_cache import pinned_source

    if cfg.data.get("painter_source") is not None:
        return cfg
    source = pinned_source(cfg.data.get("painter_cache_dir"), stored.data.get("painter_cache_dir"),
                           stored.data.get("painter_source"))
    if source is None:
        return cfg
    cfg = copy.deepcopy(cfg)
    with open_dict(cfg):
        cfg.data.painter_source = source
    return cfg


def cross_fit_folds(cfg: DictConfig) -> int:
    """``painter.cross_fit_folds`` checked: 0 when off (null or 0), else the number of folds, >= 2."""
    from .build import ConfigError

    value = cfg.painter.get(CROSS_FIT_KEY) if cfg.get("painter") is not None else None
    if value in (None, 0):
        return 0
    if not is_whole_number(value, 2):
        raise ConfigError(f"painter.{CROSS_FIT_KEY} must be null (the paper's painting) or an integer >= 2, "
                          f"got {value!r}")
    return value


def painter_run_config(cfg: DictConfig, output_dir: Path, held_out_fold: dict | None = None) -> DictConfig:
    """The configuration of the Painter's own run: the same data, recipe and trainer, cascade ``2d``,
    then ``painter_run``'s keys over it (type-checked as any override; a :class:`ConfigError` names
    the key). ``held_out_fold``: ``{index, folds}``, a cross-fitting Painter's ``data.held_out_fold``."""
    from .build import ConfigError, checkpoint_callback_configs

    sub = copy.deepcopy(cfg)  # interpolations kept: the checkpoint and log folders follow paths.output_dir
    replaced = cfg.get("painter_run") or {}
    with open_dict(sub):
        sub.cascade = {"name": "2d", "stages": [PAINTER_RUN]}
        sub.paths.output_dir = str(output_dir)
        sub.ckpt_path = None
        sub.painter.ckpt = None   # a fold's Painter must not start from one that saw its held-out scenes
        sub.painter_run = {}
        for callback in checkpoint_callback_configs(sub):
            # Its own checkpoints, where trained_painter reads them: a cascade's dirpath set to a
            # folder of its own would otherwise take the Painter's last.ckpt too.
            if callback.get("dirpath"):
                callback.dirpath = str(output_dir / "checkpoints")
        try:
            sub.merge_with(replaced)
        except (ValidationError, KeyError) as error:
            key = getattr(error, "full_key", None)
            message = getattr(error, "msg", None) or str(error)
            raise ConfigError(f"painter_run.{key}: {message}" if key else f"painter_run: {message}") from error
        if held_out_fold is not None:
            sub.data.held_out_fold = dict(held_out_fold)
    return sub


def _completed(run_dir: Path) -> bool:
    from .job_status import read_status

    try:
        return read_status(run_dir)["status"] == "completed"
    except (FileNotFoundError, ValueError):
        return False


def trained_painter(cfg: DictConfig, run_dir: Path, train_fn, resuming: bool,
                    held_out_fold: dict | None = None) -> tuple[Path, bool]:
    """The last checkpoint of the Painter run in ``run_dir``, and whether it was (re)trained now.

    Resuming the cascade (``ckpt_path`` set): a Painter run that completed is reused; one with a
    checkpoint but no completion (killed) continues from it. Otherwise it is trained from scratch."""
    checkpoint = run_dir / "checkpoints" / "last.ckpt"
    if resuming and checkpoint.is_file() and _completed(run_dir):
        log.info("resuming: the Painter run %s completed before; reusing %s", run_dir, checkpoint)
        return checkpoint, False
    sub = painter_run_config(cfg, run_dir, held_out_fold)
    if resuming and checkpoint.is_file():
        log.info("resuming: the Painter run %s stopped before it completed; continuing from %s", run_dir, checkpoint)
        with open_dict(sub):
            sub.ckpt_path = str(checkpoint)
    else:
        log.info("cascade %s paints its points: training the Painter first (%s)", cfg.cascade.name, run_dir)
    train_fn(sub)
    return checkpoint, True


def _fresh_cache(cache_dir: Path) -> None:
    """A run's own cache, about to be painted by Painters trained just now: the maps of the Painters
    it held before go (they would be refused as another source, or worse, mixed). Called under the
    folder's painting lock, whose file stays: removed with the folder, it let a second painter lock
    a new file while the first still painted."""
    from ..data.painter_cache import LOCK_FILE

    entries = [entry for entry in cache_dir.iterdir() if entry.name != LOCK_FILE] if cache_dir.is_dir() else []
    if entries:
        log.info("removing the contents of %s: painted by this folder's previous Painters", cache_dir)
    for entry in entries:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


def prepare_painted_data(cfg: DictConfig, train_fn) -> DictConfig:
    """Steps 1-3 of the module doc (and the cross-fitting Painters when ``painter.cross_fit_folds``);
    ``train_fn(cfg)`` trains a run (``mtc.engine.train.train_painter``)."""
    from .build import build_datamodule
    from .checkpoint import load_model
    from .paint import checkpoint_source, default_output_dir, find_painter

    folds = cross_fit_folds(cfg)
    output_dir = Path(cfg.paths.output_dir)
    resuming = bool(cfg.get("ckpt_path"))
    checkpoint = cfg.painter.get("ckpt")
    retrained = False
    cache_dir = None
    if checkpoint is None:
        checkpoint, retrained = trained_painter(cfg, output_dir / PAINTER_RUN, train_fn, resuming)
        cache_dir = output_dir / PAINTER_RUN / PAINTED_DIR
    checkpoint = Path(checkpoint)
    painter = _load_painter(checkpoint, load_model, find_painter)  # a bad painter.ckpt is said before any fold trains
    fold_checkpoints = []
    for index in range(folds or 0):  # every rank: each is a (DDP) fit of all of them
        fold_checkpoint, fold_retrained = trained_painter(
            cfg, output_dir / CROSS_FIT_RUNS / f"{FOLD_RUN_PREFIX}{index}", train_fn, resuming,
            held_out_fold={"index": index, "folds": folds})
        fold_checkpoints.append(fold_checkpoint)
        retrained = retrained or fold_retrained
    if folds:
        cache_dir = output_dir / CROSS_FIT_RUNS / PAINTED_DIR
    cache_dir = Path(cache_dir or default_output_dir(cfg.data.root, checkpoint))
    # The Painters' digests: what a waiting rank checks the marker against (a marker of other
    # Painters is an older painting of the folder).
    source = checkpoint_source(checkpoint, painter.output_head)
    painters = [source, *(checkpoint_source(path, "") for path in fold_checkpoints)]

    def paint_cache() -> int:
        from ..data.painter_cache import painting_lock

        datamodule = build_datamodule(cfg)
        datamodule.prepare_data()
        with painting_lock(cache_dir):  # over the clearing too: no other painter between it and the painting
            if retrained:
                _fresh_cache(cache_dir)
            if folds:
                return _paint_cross_fitted(painter, source, fold_checkpoints, datamodule, cache_dir,
                                           load_model, find_painter)
            return _paint_and_log(painter, datamodule, cache_dir, source=source)

    channels = paint_on_rank_zero(cache_dir, painters, paint_cache)
    return _painted_config(cfg, cache_dir, channels, checkpoint)


def launch_id(rank: int) -> str:
    """What every process of this launch shares, and no earlier launch did: a marker of an earlier
    painting of the same Painters (one that failed, say) is not this one's.

    * torchrun: its run id and restart count (an elastic restart is a launch of its own). Static
      rendezvous gives every launch the run id ``none`` (torchrun's default ``--rdzv-id``): on one
      node the ranks are then told by their parent, torchrun's agent; across nodes nothing tells
      the launches apart, which a warning says (pass ``--rdzv-id``).
    * SLURM: the job, the step and the requeue count (a requeued job keeps its id).
    * Lightning's own launcher: rank 0's process id (its children's parent).
    """
    run_id = os.environ.get("TORCHELASTIC_RUN_ID")
    if run_id:
        if run_id == "none":
            if os.environ.get("LOCAL_WORLD_SIZE") == os.environ.get("WORLD_SIZE"):
                run_id = f"agent {os.getppid()}"
            elif rank == 0:
                log.warning("torchrun without --rdzv-id (static rendezvous): the ranks cannot tell the painting "
                            "marker of an earlier launch of the same Painters from this one's; pass --rdzv-id=<job id>")
        return f"torchrun {run_id} restart {os.environ.get('TORCHELASTIC_RESTART_COUNT', '0')}"
    if os.environ.get("SLURM_JOB_ID"):
        return (f"slurm {os.environ['SLURM_JOB_ID']}.{os.environ.get('SLURM_STEP_ID', '')} "
                f"restart {os.environ.get('SLURM_RESTART_COUNT', '0')}")
    return f"pid {os.getpid() if rank == 0 else os.getppid()}"


def heartbeat_path(cache_dir: Path) -> Path:
    """Beside the cache, not in it: the painting removes and refills the cache folder."""
    return cache_dir.parent / f".{cache_dir.name}.painting.json"


@contextlib.contextmanager
def _heartbeat(cache_dir: Path, launch: str):
    """Rewrites :func:`heartbeat_path` every ``HEARTBEAT_SECONDS`` from a thread while the body runs."""
    from ..io import atomic_write_text

    path, stop = heartbeat_path(cache_dir), threading.Event()

    def beat(count: int) -> None:
        try:
            atomic_write_text(path, json.dumps({"launch": launch, "beat": count, "pid": os.getpid()}))
        except OSError as error:  # the painting itself will say what is wrong with the folder
            log.warning("cannot write the painting heartbeat %s: %s", path, error)

    def keep_beating() -> None:
        count = 1
        while not stop.wait(HEARTBEAT_SECONDS):
            count += 1
            beat(count)

    beat(1)  # before the painting starts, so that no waiting rank misses the first
    thread = threading.Thread(target=keep_beating, name="painting heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        path.unlink(missing_ok=True)


def paint_on_rank_zero(cache_dir: Path, painters: list[str], paint_cache) -> int:
    """``paint_cache()`` (returning the channel count) on global rank 0, which then writes the
    cache's marker; every other rank waits for that marker -- of these Painters and this launch --
    and returns its channel count. A failure on rank 0 is written to the marker too, so that the
    others stop instead of waiting forever; a rank 0 killed outright is found by its heartbeat."""
    from ..io import atomic_write_text

    marker = cache_dir / PAINTED_MARKER
    rank = global_rank()
    key = {"painters": painters, "launch": launch_id(rank)}
    if rank == 0:
        with _heartbeat(cache_dir, key["launch"]):
            try:
                channels = paint_cache()
            except BaseException as error:
                cache_dir.mkdir(parents=True, exist_ok=True)
                atomic_write_text(marker, json.dumps({**key, "failed": f"{type(error).__name__}: {error}"}))
                raise
            atomic_write_text(marker, json.dumps({**key, "channels": channels}))
        return channels
    parent = os.getppid()
    heartbeat, last_beat, beat_seen_at = heartbeat_path(cache_dir), None, time.monotonic()
    log.info("rank %d: waiting for rank 0 to paint %s", rank, cache_dir)
    while True:
        record = _read_json(marker)
        if isinstance(record, dict) and all(record.get(name) == value for name, value in key.items()):
            if "failed" in record:
                raise RuntimeError(f"rank 0 failed to paint {cache_dir}: {record['failed']}")
            return int(record["channels"])
        if os.getppid() != parent:  # Lightning's launcher (rank 0's process) is gone
            raise RuntimeError(f"rank 0 exited before painting {cache_dir}")
        beat = _read_json(heartbeat)
        if isinstance(beat, dict) and beat.get("launch") == key["launch"] and beat.get("beat") != last_beat:
            last_beat, beat_seen_at = beat.get("beat"), time.monotonic()
        elif time.monotonic() - beat_seen_at > HEARTBEAT_TIMEOUT_SECONDS:
            raise RuntimeError(f"rank 0 gave no sign of painting {cache_dir} for {HEARTBEAT_TIMEOUT_SECONDS:.0f} s "
                               f"(its heartbeat {heartbeat} stopped changing): it was killed or hangs")
        time.sleep(MARKER_POLL_SECONDS)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _painted_config(cfg: DictConfig, cache_dir, channels: int | None, checkpoint) -> DictConfig:
    """``cfg`` training on the painter cache ``cache_dir`` (``channels`` wide); the stored config says
    which Painter (``checkpoint``) painted the points."""
    painted = copy.deepcopy(cfg)
    with open_dict(painted):
        painted.data.painter_cache_dir = str(cache_dir)
        painted.data.painter_channels = channels
        painted.painter.ckpt = None if checkpoint is None else str(checkpoint)
    return painted


def _load_painter(checkpoint: Path, load_model, find_painter):
    from .build import ConfigError

    model, _ = load_model(checkpoint)
    try:
        return find_painter(model)
    except ValueError as error:  # e.g. painter.ckpt naming a 3d run
        raise ConfigError(f"painter.ckpt={checkpoint}: {error}") from error


def _paint_and_log(painter, datamodule, cache_dir: Path, **kwargs) -> int:
    from .paint import paint

    device = "cuda" if torch.cuda.is_available() else "cpu"
    report = paint(painter, datamodule, cache_dir, device=device, progress=False, **kwargs)
    for line in report.lines():
        log.info(line)
    return report.num_channels


def _paint_cross_fitted(painter, source: str, fold_checkpoints: list[Path], datamodule, cache_dir: Path,
                        load_model, find_painter) -> int:
    """val by ``painter``; fold k of train by the Painter of ``fold_checkpoints[k]``. One source string
    names them all, so the cache resumes as one and refuses any other set of Painters."""
    from ..data.folds import HeldOutFold
    from ..data.sunrgbd import SUNRGBDReader
    from .paint import checkpoint_source

    fold_painters = [_load_painter(path, load_model, find_painter) for path in fold_checkpoints]
    folds = len(fold_painters)
    names = [checkpoint_source(path, fold.output_head) for path, fold in zip(fold_checkpoints, fold_painters)]
    combined = f"cross-fit {folds} folds; val: {source}; " + "; ".join(
        f"train fold {index}: {name}" for index, name in enumerate(names))
    channels = _paint_and_log(painter, datamodule, cache_dir, splits=("val",), source=combined)
    training_scenes = SUNRGBDReader(datamodule.root, datamodule.label_version).scene_ids("train")
    for index, fold_painter in enumerate(fold_painters):
        scenes = HeldOutFold(index, folds).held_out(training_scenes)
        log.info("cross-fit: painting fold %d of %d (%d training scenes) with %s", index, folds, len(scenes),
                 fold_checkpoints[index])
        if _paint_and_log(fold_painter, datamodule, cache_dir, splits=("train",), source=combined,
                          scene_ids=scenes) != channels:
            raise ValueError(f"cross-fit: the Painter {fold_checkpoints[index]} has other classes than "
                             f"the one painting val")
    return channels

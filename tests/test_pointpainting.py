"""A painted cascade's preparation (mtc.engine.pointpainting): its Painter runs, resuming them, and
cross-fitted painting (painter.cross_fit_folds), on the real configs with tiny trainings."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf, open_dict
from test_train_eval import TINY_2D, compose_train

from mtc.data.folds import HeldOutFold
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.engine.build import ConfigError, build_datamodule
from mtc.engine.checkpoint import load_model
from mtc.engine.paint import find_painter, paint
from mtc.engine.pointpainting import cross_fit_folds, trained_painter

pytestmark = pytest.mark.usefixtures("single_torch_thread")

PAINTED = TINY_2D + ["cascade=2d3d2d3d", "evaluate=false"]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def last_checkpoint(run: Path) -> Path:
    return run / "checkpoints" / "last.ckpt"


# -- which Painter runs train, and from where ------------------------------------------------------
@pytest.mark.parametrize("resuming, state, trains_from", [
    (False, "completed", "scratch"),   # a fresh run retrains whatever the folder holds
    (True, "completed", None),         # resuming: a completed Painter is reused
    (True, "running", "checkpoint"),   # resuming: a killed one continues from its checkpoint
    (True, None, "scratch"),           # resuming before the Painter wrote a checkpoint
])
def test_a_painter_run_is_trained_reused_or_continued(tmp_path, resuming, state, trains_from):
    cfg = compose_train(tmp_path, PAINTED)
    run_dir = tmp_path / "run" / "painter"
    if state is not None:
        last_checkpoint(run_dir).parent.mkdir(parents=True)
        last_checkpoint(run_dir).write_bytes(b"weights")
        (run_dir / "status.json").write_text(json.dumps({"status": state}))
    calls = []
    checkpoint, trained = trained_painter(cfg, run_dir, calls.append, resuming)
    assert checkpoint == last_checkpoint(run_dir) and trained == (trains_from is not None)
    if trains_from is None:
        assert calls == []
        return
    (sub,) = calls
    assert sub.cascade.stages == ["painter"] and sub.paths.output_dir == str(run_dir)
    assert sub.ckpt_path == (str(checkpoint) if trains_from == "checkpoint" else None)


@pytest.mark.parametrize("value", [1, -2, 2.5, True, "two"])
def test_bad_cross_fit_folds_are_a_config_error(tmp_path, value):
    cfg = compose_train(tmp_path, PAINTED)
    OmegaConf.update(cfg, "painter.cross_fit_folds", value)
    with pytest.raises(ConfigError, match="painter.cross_fit_folds"):
        cross_fit_folds(cfg)


# -- whole trainings -------------------------------------------------------------------------------
def test_resuming_a_painted_cascade_reuses_its_painter(tmp_path):
    """``ckpt_path=last`` used to retrain the Painter, then refuse its own cache (another source)."""
    from mtc.engine.train import train

    train(compose_train(tmp_path, PAINTED + ["trainer.max_epochs=1"]))
    painter = last_checkpoint(tmp_path / "run" / "painter")
    before = digest(painter)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train(compose_train(tmp_path, PAINTED + ["trainer.max_epochs=2", "ckpt_path=last"]))
    assert digest(painter) == before
    # Resuming in place is what the checkpoint folder is kept for: Lightning's "Checkpoint directory
    # ... exists and is not empty" is muted for that fit (mtc.engine.resume_checks.resume_in_place_quiet).
    assert not [w for w in caught if "exists and is not empty" in str(w.message)]
    assert json.loads((tmp_path / "run" / "status.json").read_text())["status"] == "completed"


def test_resuming_a_painted_cascade_from_a_checkpoint_file_trains_on_its_paint(tmp_path, capsys):
    """``ckpt_path=<old run>/checkpoints/last.ckpt`` into a new folder used to train a new Painter and
    resume the Proposer on its paint; it now reads the cache the checkpoint was trained on."""
    from mtc.cli.eval import main as mtc_eval
    from mtc.data.errors import DataError
    from mtc.engine.pointpainting import paint_of_resumed_run
    from mtc.engine.resume_checks import read_resumed
    from mtc.engine.train import train

    train(compose_train(tmp_path, PAINTED + ["trainer.max_epochs=1"]))
    old_run = tmp_path / "run"
    cache = old_run / "painter" / "painted"
    checkpoint = last_checkpoint(old_run)
    new_run = tmp_path / "elsewhere"
    cfg = compose_train(tmp_path, PAINTED + ["trainer.max_epochs=2", f"ckpt_path={checkpoint}"])
    with open_dict(cfg):
        cfg.paths.output_dir = str(new_run)
    train(cfg)
    assert not (new_run / "painter").exists()  # no Painter trained, nothing painted
    stored = OmegaConf.load(new_run / "config.yaml")
    assert stored.data.painter_cache_dir == str(cache)
    assert stored.painter.ckpt == str(last_checkpoint(old_run / "painter"))
    assert json.loads((new_run / "status.json").read_text())["status"] == "completed"
    # ... and pins which Painter painted it: the folder painted again by another (mtc-paint ...
    # paint.overwrite=true) was read by mtc-eval as the paint the cascade had learnt to read.
    meta = json.loads((cache / "meta.json").read_text())
    assert stored.data.painter_source == meta["source"]
    (cache / "meta.json").write_text(json.dumps({**meta, "source": "mtc-paint other.ckpt sha256:0 head=dl3"}))
    assert mtc_eval([str(last_checkpoint(new_run)), f"eval.output_dir={tmp_path / 'eval'}", "eval.device=cpu"]) == 2
    assert "the folder was painted again since" in capsys.readouterr().err
    (cache / "meta.json").write_text(json.dumps(meta))
    # A cascade trained on that cache named by hand, without the Painter: its resume was refused for weights
    # of 4 channels where the checkpoint's have 15 (the weight check ran before the channel count was read),
    # and the resume, naming the same folder, is pinned to the paint its checkpoint trained on.
    named = TINY_2D + ["cascade=3d", "evaluate=false", f"data.painter_cache_dir={cache}"]
    on_named = compose_train(tmp_path, named + ["trainer.max_epochs=1"])
    with open_dict(on_named):
        on_named.paths.output_dir = str(tmp_path / "named")
    train(on_named)
    resumed = compose_train(tmp_path, named + ["trainer.max_epochs=2", f"ckpt_path={last_checkpoint(tmp_path / 'named')}"])
    with open_dict(resumed):
        resumed.paths.output_dir = str(tmp_path / "named")
    (cache / "meta.json").write_text(json.dumps({**meta, "source": "mtc-paint other.ckpt sha256:0 head=dl3"}))
    with pytest.raises(DataError, match="the folder was painted again since"):
        train(resumed)
    (cache / "meta.json").write_text(json.dumps(meta))
    train(resumed)
    assert OmegaConf.load(tmp_path / "named" / "config.yaml").data.painter_source == meta["source"]
    # The paint it was trained on is gone: said, naming the folder, before anything trains.
    moved = tmp_path / "moved"
    cache.rename(moved)
    with pytest.raises(ConfigError, match=f"trained on the points painted in {cache}, which is gone"):
        paint_of_resumed_run(cfg, read_resumed(checkpoint)[0], checkpoint)


def test_cross_fit_paints_each_training_scene_with_a_painter_that_never_saw_it(tmp_path):
    from mtc.engine.train import train

    from mtc.cli.eval import main as mtc_eval

    train(compose_train(tmp_path, PAINTED + ["painter.cross_fit_folds=2", "evaluate=true", "eval.pictures=0",
                                             "viz.num_scenes=0"]))
    run = tmp_path / "run"
    # mtc-eval finds the cross-fitted cache from the stored configuration and reproduces the evaluation.
    assert mtc_eval([str(last_checkpoint(run)), "eval.seeds=[0,1]", f"eval.output_dir={tmp_path / 'eval'}",
                     "eval.device=cpu"]) == 0
    assert (json.loads((tmp_path / "eval" / "metrics.json").read_text())["runs"]
            == json.loads((run / "evaluation" / "metrics.json").read_text())["runs"])
    stored = OmegaConf.load(run / "config.yaml")
    cache = run / "painter_folds" / "painted"
    assert stored.data.painter_cache_dir == str(cache)
    assert "cross-fit 2 folds" in json.loads((cache / "meta.json").read_text())["source"]
    full_cfg = compose_train(tmp_path, PAINTED)
    training_scenes = SUNRGBDReader(full_cfg.data.root).scene_ids("train")
    reference = build_datamodule(full_cfg)
    for index in range(2):
        fold_run = run / "painter_folds" / f"fold{index}"
        fold_cfg = OmegaConf.load(fold_run / "config.yaml")
        assert dict(fold_cfg.data.held_out_fold) == {"index": index, "folds": 2}
        held_out = HeldOutFold(index, 2).held_out(training_scenes)
        trained_on = build_datamodule(fold_cfg)._dataset("train", train=True).scene_ids
        assert set(trained_on).isdisjoint(held_out) and len(trained_on) + len(held_out) == len(training_scenes)
        # The cache's maps of fold k are the fold-k Painter's.
        fold_painter = find_painter(load_model(last_checkpoint(fold_run))[0])
        paint(fold_painter, reference, tmp_path / f"again{index}", splits="train", scene_ids=held_out, progress=False)
        for scene in held_out:
            np.testing.assert_array_equal(_raw(cache, scene), _raw(tmp_path / f"again{index}", scene))
    # val: the Painter trained on every training scene, the one the model keeps.
    assert stored.painter.ckpt == str(last_checkpoint(run / "painter"))
    full_painter = find_painter(load_model(last_checkpoint(run / "painter"))[0])
    paint(full_painter, reference, tmp_path / "val", splits="val", progress=False)
    for scene in SUNRGBDReader(full_cfg.data.root).scene_ids("val"):
        np.testing.assert_array_equal(_raw(cache, scene), _raw(tmp_path / "val", scene))
    # Resuming reuses all three Painters and their cache.
    painters = {path: digest(path) for path in run.glob("painter*/**/last.ckpt")}
    assert len(painters) == 3
    train(compose_train(tmp_path, PAINTED + ["painter.cross_fit_folds=2", "trainer.max_epochs=2", "ckpt_path=last"]))
    assert {path: digest(path) for path in painters} == painters


def _raw(cache: Path, scene: str) -> np.ndarray:
    with np.load(cache / "probs" / f"{scene}.npz") as stored:
        return stored["probs"]


def test_under_ddp_only_rank_zero_paints_and_the_others_wait_for_its_marker(tmp_path, monkeypatch):
    """Every rank used to paint the cache after the Painter's DDP fit while rank 0 removed it under
    them ('Directory not empty', or a cache written twice at once)."""
    import threading

    from mtc.engine import pointpainting
    from mtc.engine.pointpainting import PAINTED_MARKER, launch_id, paint_on_rank_zero

    cache = tmp_path / "painted"
    painted = []

    def paint_cache():
        painted.append(True)
        cache.mkdir(exist_ok=True)
        return 11

    def write_marker(**record):
        (cache / PAINTED_MARKER).write_text(json.dumps(record))

    monkeypatch.delenv("TORCHELASTIC_RUN_ID", raising=False)
    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    monkeypatch.setattr(pointpainting, "MARKER_POLL_SECONDS", 0.01)
    monkeypatch.setattr(pointpainting, "global_rank", lambda: 1)
    ours = launch_id(1)    # under Lightning's launcher: rank 0's pid, the waiting rank's parent
    assert ours == f"pid {os.getppid()}" and launch_id(0) == f"pid {os.getpid()}"
    # Neither a marker of other Painters (an older painting of the folder) nor one of the same
    # Painters from an earlier launch -- a failed one, say -- ends the wait.
    cache.mkdir()
    write_marker(painters=["old"], launch=ours, channels=5)
    threading.Timer(0.1, lambda: write_marker(painters=["new"], launch="pid 1", failed="OSError: old")).start()
    writer = threading.Timer(0.3, lambda: write_marker(painters=["new"], launch=ours, channels=11))
    writer.start()
    assert paint_on_rank_zero(cache, ["new"], paint_cache) == 11 and not painted
    writer.join()
    write_marker(painters=["new"], launch=ours, failed="OSError: disk full")
    with pytest.raises(RuntimeError, match="rank 0 failed to paint .*painted: OSError: disk full"):
        paint_on_rank_zero(cache, ["new"], paint_cache)
    assert not painted
    monkeypatch.setenv("SLURM_JOB_ID", "77")
    monkeypatch.setenv("SLURM_STEP_ID", "0")
    monkeypatch.delenv("SLURM_RESTART_COUNT", raising=False)
    assert launch_id(0) == launch_id(3) == "slurm 77.0 restart 0"
    monkeypatch.setenv("SLURM_RESTART_COUNT", "1")  # a requeued job keeps its id: its failed marker is not ours
    assert launch_id(0) == launch_id(3) == "slurm 77.0 restart 1"
    monkeypatch.delenv("SLURM_JOB_ID")

    shutil.rmtree(cache)
    monkeypatch.setattr(pointpainting, "global_rank", lambda: 0)
    assert launch_id(0) == f"pid {os.getpid()}"
    assert paint_on_rank_zero(cache, ["new"], paint_cache) == 11 and painted == [True]
    assert json.loads((cache / PAINTED_MARKER).read_text()) == {"painters": ["new"], "launch": launch_id(0),
                                                                 "channels": 11}

    def failing():
        raise OSError("disk full")

    with pytest.raises(OSError):
        paint_on_rank_zero(cache, ["newer"], failing)
    assert json.loads((cache / PAINTED_MARKER).read_text())["failed"] == "OSError: disk full"


def test_a_torchrun_launch_is_told_from_the_earlier_ones(monkeypatch, caplog):
    """Static rendezvous gives every torchrun launch the run id "none", and an elastic restart keeps
    its run's id: a failed launch's marker stopped the next launch's waiting ranks at once."""
    from mtc.engine.pointpainting import launch_id

    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "3f2a")
    monkeypatch.setenv("TORCHELASTIC_RESTART_COUNT", "2")
    assert launch_id(0) == launch_id(5) == "torchrun 3f2a restart 2"
    monkeypatch.setenv("TORCHELASTIC_RUN_ID", "none")
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "4")  # one node: the ranks are the children of one agent
    assert launch_id(0) == launch_id(3) == f"torchrun agent {os.getppid()} restart 2"
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")  # two nodes, two agents: nothing tells the launches apart
    with caplog.at_level("WARNING", logger="mtc.engine.pointpainting"):
        assert launch_id(0) == launch_id(3) == "torchrun none restart 2"
    assert "pass --rdzv-id" in caplog.text


def test_a_waiting_rank_gives_up_when_rank_zeros_heartbeat_stops(tmp_path, monkeypatch):
    """Under srun the ranks are siblings: a SIGKILLed rank 0 left the others polling for its marker
    until the job's time limit."""
    import threading

    from mtc.engine import pointpainting
    from mtc.engine.pointpainting import PAINTED_MARKER, heartbeat_path, launch_id, paint_on_rank_zero

    cache = tmp_path / "painted"
    monkeypatch.delenv("TORCHELASTIC_RUN_ID", raising=False)
    monkeypatch.delenv("SLURM_JOB_ID", raising=False)
    monkeypatch.setattr(pointpainting, "MARKER_POLL_SECONDS", 0.01)
    monkeypatch.setattr(pointpainting, "HEARTBEAT_TIMEOUT_SECONDS", 0.3)
    monkeypatch.setattr(pointpainting, "global_rank", lambda: 1)
    ours = launch_id(1)
    with pytest.raises(RuntimeError, match=r"rank 0 gave no sign of painting .*painted for 0 s .*stopped changing"):
        paint_on_rank_zero(cache, ["new"], None)  # no heartbeat at all

    def beating(launch: str, beats: int):
        for count in range(beats):
            heartbeat_path(cache).write_text(json.dumps({"launch": launch, "beat": count}))
            time.sleep(0.05)

    # An earlier launch's heartbeat is not rank 0's.
    other = threading.Thread(target=beating, args=("pid 1", 20))
    other.start()
    with pytest.raises(RuntimeError, match="gave no sign"):
        paint_on_rank_zero(cache, ["new"], None)
    other.join()
    # A rank 0 that keeps beating is waited for past the timeout, until its marker: it beats until
    # the marker is there, written after 0.7 s (> the 0.3 s timeout), and 11 channels come only from it.
    painted = threading.Event()

    def beating_until_painted():
        count = 0
        while not painted.is_set():
            heartbeat_path(cache).write_text(json.dumps({"launch": ours, "beat": count}))
            count += 1
            time.sleep(0.05)

    def write_marker():
        (cache / PAINTED_MARKER).write_text(json.dumps({"painters": ["new"], "launch": ours, "channels": 11}))
        painted.set()

    alive = threading.Thread(target=beating_until_painted)
    alive.start()
    cache.mkdir()
    threading.Timer(0.7, write_marker).start()
    assert paint_on_rank_zero(cache, ["new"], None) == 11
    alive.join()

    # Rank 0 beats while it paints, beside the cache it removes and refills, and clears up after.
    monkeypatch.setattr(pointpainting, "global_rank", lambda: 0)
    seen = []

    def paint_cache():
        shutil.rmtree(cache)
        cache.mkdir()
        seen.append(json.loads(heartbeat_path(cache).read_text()))
        return 11

    assert paint_on_rank_zero(cache, ["new"], paint_cache) == 11
    assert seen[0]["launch"] == launch_id(0) and seen[0]["beat"] >= 1 and heartbeat_path(cache).parent == tmp_path
    assert not heartbeat_path(cache).exists()


def test_painter_ckpt_of_a_run_without_a_painter_is_a_config_error(tmp_path):
    from mtc.engine.pointpainting import _load_painter

    class NoPainter:
        stages = {"proposer": None}

    with pytest.raises(ConfigError, match=r"painter.ckpt=run3d.ckpt: the model has no Painter stage"):
        _load_painter(Path("run3d.ckpt"), lambda path: (NoPainter(), None), find_painter)


def test_a_named_cache_without_its_channel_count_gives_it_to_the_config(tmp_path):
    """data.painter_cache_dir without data.painter_channels built a Proposer for 0 painted channels,
    and the fit failed at its first batch."""
    from mtc.data.errors import DataError
    from mtc.data.painter_cache import PainterCache, PainterCacheWriter
    from mtc.engine.pointpainting import with_painted_channels

    PainterCacheWriter(tmp_path / "cache", 3, ["background", "a", "b"], downsample=4, source="Painter A")
    cfg = OmegaConf.create({"data": {"painter_cache_dir": str(tmp_path / "cache"), "painter_channels": None}})
    painted = with_painted_channels(cfg)
    assert painted.data.painter_channels == 3 and cfg.data.painter_channels is None
    # The paint the run trains on is pinned too: a resume or mtc-eval refuses the folder painted again since.
    assert painted.data.painter_source == "Painter A"
    with pytest.raises(DataError, match=r"meta.json: painter cache was painted by 'Painter A', but the run was trained "
                                        r"on the paint of 'Painter B' \(data.painter_source\): the folder was painted "
                                        r"again since"):
        PainterCache(tmp_path / "cache", 3, "Painter B")
    given = OmegaConf.create({"data": {"painter_cache_dir": str(tmp_path / "cache"), "painter_channels": 5}})
    with pytest.raises(DataError, match="painter cache has 3 channels but the configuration expects 5"):
        with_painted_channels(given)
    pinned = OmegaConf.create({"data": {"painter_cache_dir": str(tmp_path / "cache"), "painter_channels": 3,
                                        "painter_source": "Painter A"}})
    assert with_painted_channels(pinned) is pinned       # checked by the DataModule
    with pytest.raises(DataError, match="gone: painter cache folder does not exist"):
        with_painted_channels(OmegaConf.create({"data": {"painter_cache_dir": str(tmp_path / "gone"),
                                                         "painter_channels": None}}))

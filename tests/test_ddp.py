"""DDP: the samplers shard without Lightning's re-wrapping; a 2-process CPU (gloo) run of mtc-train
trains on disjoint shards, and its validation -- every rank's scenes gathered -- gives the figures a
single process gets from the same weights on the same data."""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
import torch
from pytorch_lightning.callbacks import Callback

from mtc.data.dataset import EpochSampler, EvaluationSampler
from tiny_runs import TINY_IMAGES, TINY_PROPOSER, free_port

TESTS = Path(__file__).resolve().parent
DDP_TIMEOUT_S = 900  # about 90 s on an idle 2-core machine; far more when the cores are shared

# 8 training scenes: 4 per rank in batches of 2 (a batch of 1 cannot train batch norm); 3 validation scenes: 2 + 1, uneven on purpose (a
# padded DistributedSampler would evaluate 4, one twice).
TINY_DDP = [
    *TINY_PROPOSER,
    *TINY_IMAGES,
    "cascade=3d2d",
    "logger=csv",
    "evaluate=false",
    "data.synthesize.train=8",
    "data.synthesize.val=3",
    "seg3dto2d.fusion.points_per_proposal=64",
    "trainer=ddp",
    "trainer.accelerator=cpu",
    "trainer.devices=2",
    "trainer.sync_batchnorm=false",
    "trainer.max_epochs=1",
    "trainer.check_val_every_n_epoch=1",
    "trainer.enable_progress_bar=true",  # the default: rank 0's bar asks for the epoch's figures first
    "trainer.enable_model_summary=false",
]


class RecordScenes(Callback):
    """Writes the scenes each rank trained and validated on, its training batches' total losses and
    sizes, and a digest of its random state at its first training batch, to
    ``<folder>/scenes_rank<r>.json``."""

    def __init__(self, folder: str):
        self.folder = Path(folder)
        self.seen = {"train": [], "val": [], "losses": []}

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.seen["train"] += list(batch["scene_id"])
        self.seen.setdefault("rng", hashlib.sha1(torch.get_rng_state().numpy().tobytes()).hexdigest())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        self.seen["losses"].append([float(loss), len(batch["scene_id"])])

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        self.seen["val"] += list(batch["scene_id"])

    def on_fit_end(self, trainer, pl_module):
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / f"scenes_rank{trainer.global_rank}.json").write_text(json.dumps(self.seen))


# -- the samplers ------------------------------------------------------------------------------------
@pytest.mark.parametrize("size, world", [(10, 2), (7, 3), (2, 4)])
def test_epoch_sampler_shards_cover_the_epochs_permutation_with_equal_lengths(size, world):
    shards = [list(EpochSampler(size, seed=3, num_replicas=world, rank=r)) for r in range(world)]
    alone = [key.index for key in EpochSampler(size, seed=3)]
    assert len({len(s) for s in shards}) == 1 == len({len(EpochSampler(size, num_replicas=world, rank=r))
                                                       for r in range(world)})
    interleaved = [shards[r][i].index for i in range(len(shards[0])) for r in range(world)]
    assert interleaved[:size] == alone  # rank r takes positions r, r + world, ... of the same permutation
    assert set(interleaved[size:]) <= set(alone) and len(interleaved) - size < world  # padding: < 1 per rank
    assert {key.epoch for shard in shards for key in shard} == {0}


def test_epoch_sampler_resume_skips_the_consumed_keys_of_its_own_shard():
    sampler = EpochSampler(9, seed=1, num_replicas=2, rank=1)
    sampler.set_epoch(4)
    epoch4 = list(sampler)
    sampler.resume(4, 2)
    assert list(sampler) == epoch4[2:]
    assert [k.epoch for k in sampler] == [5] * len(epoch4)  # the skip holds for one pass only
    sampler.resume(6, 1)
    sampler.set_epoch(7)  # a pass of another epoch than the resumed one skips nothing
    assert len(list(sampler)) == len(epoch4) == 5
    with pytest.raises(ValueError, match="rank 2"):
        EpochSampler(4, num_replicas=2, rank=2)


def test_evaluation_sampler_visits_each_scene_once_and_is_not_replaced_by_lightning():
    from torch.utils.data import DistributedSampler

    sampler = EvaluationSampler(5)
    assert list(sampler) == [0, 1, 2, 3, 4] and len(sampler) == 5
    assert isinstance(sampler, DistributedSampler) and isinstance(EpochSampler(3), DistributedSampler)


def test_evaluation_sampler_shards_whole_batches_so_each_scene_keeps_its_batch_mates(monkeypatch):
    import mtc.data.dataset as dataset

    sampler = EvaluationSampler(7, batch_size=2)
    assert list(sampler) == list(range(7))
    shards = {}
    for rank in (0, 1):
        monkeypatch.setattr(dataset, "distributed_world", lambda rank=rank: (2, rank))
        shards[rank] = list(sampler)
        assert len(sampler) == len(shards[rank])
    # single process: batches [0 1] [2 3] [4 5] [6]; rank 0 takes the 1st and 3rd, rank 1 the others
    assert shards == {0: [0, 1, 4, 5], 1: [2, 3, 6]}
    with pytest.raises(ValueError, match="batch_size"):
        EvaluationSampler(3, batch_size=0)


# -- a 2-process run ---------------------------------------------------------------------------------
# The evaluation figures the stages log every validation epoch (mtc.models.detector / segmenter); the
# training losses' gathering has a test of its own.
METRICS = ("mAP", "AP@0.25", "AP@0.50", "AP@0.75", "mIoU", "mIoU_objects", "pixel_accuracy")


def is_metric(key: str) -> bool:
    return key.startswith(("val/proposer/", "val/seg3dto2d/")) and key.rsplit("/", 1)[1] in METRICS


def read_last_validation(csv_path: Path) -> dict[str, float]:
    rows = [row for row in csv.DictReader(csv_path.open()) if row.get("val/proposer/mAP")]
    assert rows, f"no validation row in {csv_path}"
    return {key: float(value) for key, value in rows[-1].items() if is_metric(key) and value != ""}


def run_ddp(root: Path, name: str, overrides: list[str], expect_success: bool = True) -> subprocess.CompletedProcess:
    """``mtc-train *overrides`` as a 2-process run (the overrides bring ``trainer=ddp`` and its
    devices), with ``root`` as MTC_ROOT and its working directory; its output goes to ``<root>/<name>.log``."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               HYDRA_FULL_ERROR="1", MTC_ROOT=str(root), OMP_NUM_THREADS="1", MASTER_PORT=str(free_port()))
    command = [sys.executable, "-m", "mtc.cli.train", *overrides]
    log = root / f"{name}.log"
    # A session of its own, so that ending it ends rank 1 too (Lightning starts it as rank 0's child).
    with log.open("w") as stream:
        process = subprocess.Popen(command, cwd=root, env=env, stdout=stream, stderr=subprocess.STDOUT,
                                   start_new_session=True)
        try:
            returncode = process.wait(timeout=DDP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            returncode = None
        finally:
            with contextlib.suppress(ProcessLookupError):   # a rank left behind by a failed run
                os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    if returncode is None:
        pytest.fail(f"the 2-process run took over {DDP_TIMEOUT_S} s; its log ends:\n{log.read_text()[-4000:]}")
    if expect_success:
        assert returncode == 0, log.read_text()[-8000:]
    return subprocess.CompletedProcess(command, returncode, log.read_text())


@pytest.fixture(scope="module")
def ddp_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    run = root / "run"
    run_ddp(root, "run", [*TINY_DDP, f"hydra.run.dir={run}", "+callbacks.record._target_=test_ddp.RecordScenes",
                          f"+callbacks.record.folder={run / 'scenes'}"])
    return run


def test_ddp_ranks_train_on_disjoint_shards_and_validate_every_scene_once(ddp_run):
    ranks = [json.loads((ddp_run / "scenes" / f"scenes_rank{r}.json").read_text()) for r in (0, 1)]
    train = [scene for rank in ranks for scene in rank["train"]]
    assert len(train) == 8 and len(set(train)) == 8  # 8 scenes, 4 per rank, none twice
    assert all(len(rank["train"]) == 4 for rank in ranks)
    validated = Counter(scene for rank in ranks for scene in rank["val"])
    assert len(validated) == 3 and set(validated.values()) == {1}
    assert sorted(len(rank["val"]) for rank in ranks) == [1, 2]


def test_ddp_run_logs_its_reduced_epoch_figures_without_lightnings_sync_dist_advice(ddp_run):
    """The epoch losses and the train / val metrics are reduced over the ranks before they are
    logged; Lightning, which cannot know that, advised ``sync_dist=True`` for each of them (34
    warnings in this run, 35 in a painted 2d3d2d3d)."""
    log = (ddp_run.parent / "run.log").read_text()
    assert "train/seg3dto2d/loss_epoch" in (ddp_run / "csv" / "version_0" / "metrics.csv").read_text()
    assert "sync_dist=True)` when logging on epoch level" not in log


def test_ddp_ranks_draw_random_streams_of_their_own_and_the_checkpoint_keeps_each(ddp_run):
    """Every rank was seeded alike, so they drew the same dropout masks, fusion dropout and point
    samplings for their different scenes; the checkpoint kept rank 0's stream alone."""
    ranks = [json.loads((ddp_run / "scenes" / f"scenes_rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["rng"] != ranks[1]["rng"]
    checkpoint = torch.load(ddp_run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    states = checkpoint["callbacks"]["RNGState"]["ranks"]
    assert len(states) == 2 and not torch.equal(states[0]["torch"], states[1]["torch"])


def _rank_streams_round_trip(rank: int, world: int, init_file: str, results: str) -> None:
    """One process of the test below: its stream, saved by RNGState and restored by a fresh one."""
    from types import SimpleNamespace

    import pytorch_lightning as pl

    from mtc.engine.resume import RNGState

    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        trainer = SimpleNamespace(world_size=world, global_rank=rank, global_step=0)
        pl.seed_everything(7, verbose=False)
        saving = RNGState()
        saving.setup(trainer, None, "fit")
        saving.on_train_start(trainer, None)
        torch.rand(5)                      # some training
        stored = saving.state_dict()       # a collective, as in every rank's save_checkpoint
        continued = torch.rand(3)
        pl.seed_everything(8, verbose=False)  # a new process of the resume
        loading = RNGState()
        loading.setup(trainer, None, "fit")
        loading.on_train_start(trainer, None)
        loading.load_state_dict(stored)
        loading.on_train_batch_start(trainer, None, None, 0)
        resumed = torch.rand(3)
        torch.save({"continued": continued, "resumed": resumed, "stored": len(stored["ranks"])},
                   f"{results}/rank{rank}.pt")
    finally:
        torch.distributed.destroy_process_group()


def test_rng_state_saves_every_ranks_stream_and_a_resume_restores_each_its_own(tmp_path):
    import torch.multiprocessing as multiprocessing

    multiprocessing.spawn(_rank_streams_round_trip, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2)
    results = [torch.load(tmp_path / f"rank{rank}.pt", weights_only=True) for rank in (0, 1)]
    for result in results:
        assert result["stored"] == 2
        assert torch.equal(result["resumed"], result["continued"])  # each rank continues its own stream
    assert not torch.equal(results[0]["continued"], results[1]["continued"])


def test_rng_state_of_fewer_processes_restores_the_ones_it_has_and_warns():
    from types import SimpleNamespace

    from mtc.engine.resume import RNGState

    torch.manual_seed(3)
    [state] = RNGState().state_dict()["ranks"]
    expected = torch.rand(4)
    # a checkpoint of one process; one of before the per-rank streams
    for stored, warning in (({"ranks": [state]}, "holds the random streams of 1 process"),
                            (state, "written before each DDP rank had a random stream of its own")):
        callback = RNGState()
        callback.load_state_dict(stored)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr("mtc.engine.resume.distributed_world", lambda: (2, 0))
            callback.setup(None, None, "fit")
            with pytest.warns(UserWarning, match=warning):
                callback.on_train_batch_start(SimpleNamespace(global_step=4), None, None, 0)
        assert torch.equal(torch.rand(4), expected)
    other = RNGState()
    other.load_state_dict({"ranks": [state]})
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("mtc.engine.resume.distributed_world", lambda: (2, 1))
        other.setup(None, None, "fit")
        with pytest.warns(UserWarning):
            other.on_train_batch_start(SimpleNamespace(global_step=4), None, None, 0)
    assert not torch.equal(torch.rand(4), expected)  # rank 1 has no state: a new stream, not rank 0's


def test_a_killed_ddp_run_resumes_to_the_weights_of_the_uninterrupted_one(tmp_path):
    """Each rank continues its own random stream and its own shard where the kill stopped it. The
    kill is an exception on both ranks before step 6 (test_resume's KillAtStep); the 3d2d cascade
    draws from the global generators in training (fusion sampling and dropout), so a rank that
    resumed another rank's stream would end with other weights."""
    kill_at_step = 5   # 6 scenes a rank in batches of 2: 3 steps an epoch; a checkpoint every 2 steps
    ddp_resume = [*TINY_DDP, "data.synthesize.train=12", "trainer.max_epochs=2",
                  "callbacks.step_checkpoint.every_n_train_steps=2"]
    uninterrupted, killed = tmp_path / "uninterrupted", tmp_path / "killed"
    run_ddp(tmp_path, "uninterrupted", [*ddp_resume, f"hydra.run.dir={uninterrupted}"])
    crash = run_ddp(tmp_path, "killed", [*ddp_resume, f"hydra.run.dir={killed}",
                                         "+callbacks.kill._target_=test_resume.KillAtStep",
                                         f"+callbacks.kill.step={kill_at_step}"], expect_success=False)
    assert crash.returncode != 0 and f"killed after step {kill_at_step}" in crash.stdout
    checkpoint = torch.load(killed / "checkpoints" / "last.ckpt", weights_only=True)
    assert checkpoint["global_step"] == 4  # the step-4 checkpoint: epoch 1 after its first batch
    position = checkpoint["callbacks"]["DataPosition"]
    assert (position["epoch"], position["batches_done"], position["order"]["processes"]) == (1, 1, 2)
    assert len(checkpoint["callbacks"]["RNGState"]["ranks"]) == 2
    run_ddp(tmp_path, "resumed", [*ddp_resume, f"hydra.run.dir={killed}", "ckpt_path=last"])
    weights = [torch.load(run / "checkpoints" / "last.ckpt", weights_only=True) for run in (uninterrupted, killed)]
    assert weights[0]["global_step"] == weights[1]["global_step"] == 6
    assert weights[0]["state_dict"].keys() == weights[1]["state_dict"].keys()
    for key, value in weights[0]["state_dict"].items():
        assert torch.equal(value, weights[1]["state_dict"][key]), key


def test_ddp_epoch_training_losses_are_the_mean_over_every_ranks_batches(ddp_run):
    """They were rank 0's shard's alone; a step's value stays the rank's own (no collective per step)."""
    ranks = [json.loads((ddp_run / "scenes" / f"scenes_rank{r}.json").read_text()) for r in (0, 1)]
    losses = [(loss, size) for rank in ranks for loss, size in rank["losses"]]
    everyone = sum(loss * size for loss, size in losses) / sum(size for _, size in losses)
    rank0 = sum(loss * size for loss, size in ranks[0]["losses"]) / sum(size for _, size in ranks[0]["losses"])
    assert abs(everyone - rank0) > 1e-4  # the shards' losses differ, so the test tells the two apart
    rows = list(csv.DictReader(next((ddp_run / "csv").rglob("metrics.csv")).open()))
    [logged] = [float(row["train/loss_epoch"]) for row in rows if row.get("train/loss_epoch")]
    assert logged == pytest.approx(everyone, rel=1e-5)
    assert any(row.get("train/seg3dto2d/loss_epoch") for row in rows)  # every stage's too, under its name


def test_ddp_validation_equals_a_single_process_validation_of_the_same_weights(ddp_run, single_torch_thread):
    # One thread, as each rank had (OMP_NUM_THREADS=1): with two, the convolutions sum in another
    # order and the proposals move by ~1e-7, enough to change the AP of this barely trained model
    # (AP@0.25 0.00413 against the ranks' 0.00424 on 2026-12-20) -- rounding, not the gathering.
    import pytorch_lightning as pl

    from mtc.engine.build import build_datamodule
    from mtc.engine.checkpoint import load_model

    gathered = read_last_validation(next((ddp_run / "csv").rglob("metrics.csv")))
    assert {"val/proposer/mAP", "val/proposer/AP@0.25", "val/seg3dto2d/dl3+aux/mIoU"} <= set(gathered)
    model, cfg = load_model(ddp_run / "checkpoints" / "last.ckpt")
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                         enable_model_summary=False)
    trainer.validate(model, datamodule=build_datamodule(cfg))
    single = {key: float(value) for key, value in trainer.callback_metrics.items() if is_metric(key)}
    assert single.keys() == gathered.keys()
    assert single == pytest.approx(gathered, rel=1e-6, abs=1e-7)
    assert not torch.distributed.is_initialized()


def test_fewer_validation_batches_than_processes_is_refused_before_the_fit(tmp_path):
    """A rank without a validation batch failed at the first validation, after the training before it."""
    from omegaconf import OmegaConf

    from mtc.engine.build import ConfigError
    from mtc.engine.preflight import check_validation_shards

    def cfg(val, eval_batch_size, **trainer):
        return OmegaConf.create({"trainer": trainer, "data": {
            "root": str(tmp_path / "not_yet"), "batch_size": 2, "eval_batch_size": eval_batch_size,
            "synthesize": {"val": val}}})

    with pytest.raises(ConfigError, match=r"the 5 validation scenes make 1 batch\(es\) of data.eval_batch_size=8, "
                                          r"fewer than the 2 DDP processes .*use data.eval_batch_size<=4$"):
        check_validation_shards(cfg(5, 8), 2)
    with pytest.raises(ConfigError, match="use at most 3 processes, or more validation scenes"):
        check_validation_shards(cfg(3, None), 4)
    for ok in [(cfg(5, 4), 2), (cfg(5, 8), 1), (cfg(5, 8, limit_val_batches=0), 2), (cfg(3, 1), 3)]:
        check_validation_shards(*ok)
    # The split file, when there is one, counts the scenes.
    (tmp_path / "not_yet").mkdir()
    (tmp_path / "not_yet" / "val_data_idx.txt").write_text("1\n2\n")
    with pytest.raises(ConfigError, match="the 2 validation scenes"):
        check_validation_shards(cfg(50, 2), 2)


def test_a_fit_gives_back_the_cpu_threads_lightning_split_between_its_processes(monkeypatch):
    """Lightning's DDP launcher sets each process's share of the CPU threads and leaves it: rank 0
    evaluated alone on it after the fit (its boxes an ulp off mtc-eval's on a 2-core CPU), and a
    painted cascade's fit inherited the Painter's OMP_NUM_THREADS."""
    from lightning_fabric.utilities.distributed import _set_num_threads_if_needed

    from mtc.engine.train import cpu_threads_kept

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr("lightning_fabric.utilities.distributed._num_cpus_available", lambda: 4)
    before = torch.get_num_threads()
    try:
        # Not the 1 that the launcher sets (make test's workers run on one thread each): else giving
        # the threads back and leaving them split look the same.
        torch.set_num_threads(3)
        with cpu_threads_kept():
            _set_num_threads_if_needed(num_processes=4)  # what the launcher does at fit time
            assert torch.get_num_threads() == 1 and os.environ["OMP_NUM_THREADS"] == "1"
        assert torch.get_num_threads() == 3 and "OMP_NUM_THREADS" not in os.environ
        monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's own setting is kept as it was
        with cpu_threads_kept():
            os.environ["OMP_NUM_THREADS"] = "1"
        assert os.environ["OMP_NUM_THREADS"] == "3"
    finally:
        torch.set_num_threads(before)

"""Faults: a run killed mid-epoch resumes with ``ckpt_path=last`` and ends exactly like an uninterrupted
run; the same seed gives the same metrics (and another seed other ones) on CPU."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict
from pytorch_lightning.callbacks import Callback
from tiny_runs import TINY_IMAGES, TINY_PROPOSER

# 6 training scenes in batches of 2: 3 steps an epoch; a step checkpoint every 2 steps. The 3d3d cascade
# draws from torch's global RNG in training (the Refiner's dropout and RoI point sampling).
TINY = [
    *TINY_PROPOSER,
    *TINY_IMAGES,
    "cascade=3d3d",
    "refiner=pointnet_small",
    "logger=none",
    "evaluate=false",
    "data.synthesize.train=6",
    "data.synthesize.val=3",
    "refiner.points_per_roi=32",
    "refiner.eval_points_per_roi=32",
    "trainer.max_epochs=2",
    "trainer.check_val_every_n_epoch=1",
    "trainer.accelerator=cpu",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
    "callbacks.step_checkpoint.every_n_train_steps=2",
]
STEPS_PER_EPOCH = 3
KILL_AT_STEP = 5  # the run dies before its 6th step (epoch 1, batch 2); last.ckpt is the step-4 one


class Killed(RuntimeError):
    pass


class KillAtStep(Callback):
    """Raises at the start of the batch that would make optimizer step ``step + 1``: the crash of a
    run that had done ``step`` steps (Hydra instantiates it from ``+callbacks.kill``)."""

    def __init__(self, step: int):
        self.step = step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.step:
            raise Killed(f"killed after step {self.step}")


def compose_run(data_root: Path, output_dir: Path, overrides: list[str]):
    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        cfg = compose("train", overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(data_root)
        cfg.paths.output_dir = str(output_dir)
        cfg.hydra.runtime.output_dir = str(output_dir)
        cfg.hydra.job.num = 0
    HydraConfig.instance().set_config(cfg)
    return cfg


def fit(data_root: Path, output_dir: Path, overrides: list[str] = ()):
    """mtc-train's fit (:func:`mtc.engine.train.train`, no evaluation); returns the trained model and
    the last validation epoch's full detection figures."""
    from mtc.engine import build
    from mtc.engine.train import train

    built = {}
    original = build.build_model

    def keep_model(cfg, *args, **kwargs):  # train() builds its own model: keep a handle on it
        built["model"] = original(cfg, *args, **kwargs)
        return built["model"]

    cfg = compose_run(data_root, output_dir, TINY + list(overrides))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("mtc.engine.train.build_model", keep_model)
        train(cfg)
    model = built["model"]
    detections = {name: stage.last_validation.to_flat_dict() for name, stage in model.stages.items()}
    return model, detections


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    return root, fit(root, root / "uninterrupted")


def kill_and_resume(root: Path, name: str, kill_at_step: int, overrides: list[str] = ()):
    """Train until the crash before step ``kill_at_step + 1``, then resume with ``ckpt_path=last``;
    returns the checkpoint the crash left and the resumed run's (model, figures)."""
    with pytest.raises(Killed):
        fit(root, root / name, [*overrides, f"+callbacks.kill._target_={__name__}.KillAtStep",
                                f"+callbacks.kill.step={kill_at_step}"])
    crash = root / f"{name}_crash.ckpt"  # the resumed run overwrites last.ckpt
    crash.write_bytes((root / name / "checkpoints" / "last.ckpt").read_bytes())
    checkpoint = torch.load(crash, weights_only=True)
    return checkpoint, fit(root, root / name, [*overrides, "ckpt_path=last"])


@pytest.fixture(scope="module")
def mid_epoch(uninterrupted):
    root, _ = uninterrupted
    return kill_and_resume(root, "mid_epoch", KILL_AT_STEP)


def test_the_kill_left_a_mid_epoch_checkpoint_with_rng_and_data_position(uninterrupted, mid_epoch):
    checkpoint, _ = mid_epoch
    assert checkpoint["global_step"] == 4 and checkpoint["epoch"] == 1  # 1 of epoch 1's 3 batches done
    states = checkpoint["callbacks"]
    position = states["DataPosition"]
    assert {key: position[key] for key in ("epoch", "batches_done", "batches_in_epoch", "epoch_ended")} == {
        "epoch": 1, "batches_done": 1, "batches_in_epoch": STEPS_PER_EPOCH, "epoch_ended": False}
    assert {key: position["order"][key] for key in ("processes", "scenes", "batch_size")} == {
        "processes": 1, "scenes": 6, "batch_size": 2}
    [rng] = states["RNGState"]["ranks"]  # one process, one stream
    assert rng["torch"].dtype == torch.uint8 and len(rng["python"]["state"]) == 625
    assert rng["numpy"]["keys"].shape == (624,)
    assert not any(p.name.endswith(".tmp") for p in (uninterrupted[0] / "mid_epoch" / "checkpoints").iterdir())


def same_figures(first: dict, second: dict) -> bool:
    """Equal to the last digit, NaN (the AP of a class the validation scenes lack) equal to NaN."""
    return json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)


def assert_same_run(first, second) -> None:
    (model_a, figures_a), (model_b, figures_b) = first, second
    weights_a, weights_b = model_a.state_dict(), model_b.state_dict()
    assert weights_a.keys() == weights_b.keys()
    for key in weights_a:
        assert torch.equal(weights_a[key], weights_b[key]), key
    assert same_figures(figures_a, figures_b)


def test_resumed_run_ends_with_the_weights_and_metrics_of_the_uninterrupted_one(uninterrupted, mid_epoch):
    _, reference = uninterrupted
    assert_same_run(reference, mid_epoch[1])
    assert set(reference[1]) == {"proposer", "refiner"} and "mAP" in reference[1]["refiner"]


@pytest.fixture(scope="module")
def epoch_end(uninterrupted):
    root, _ = uninterrupted
    return kill_and_resume(root, "epoch_end", STEPS_PER_EPOCH)  # dies as epoch 1 starts


def test_resume_from_an_epoch_end_checkpoint_continues_with_the_next_epochs_data(uninterrupted, epoch_end):
    _, reference = uninterrupted
    checkpoint, resumed = epoch_end
    assert checkpoint["global_step"] == STEPS_PER_EPOCH
    position = checkpoint["callbacks"]["DataPosition"]
    assert (position["epoch"], position["batches_done"], position["epoch_ended"]) == (0, STEPS_PER_EPOCH, True)
    assert_same_run(reference, resumed)


def resume_again(root: Path, name: str, **patches):
    """Resume the mid-epoch crash's checkpoint once more, with ``patches`` set on mtc.engine.resume."""
    from mtc.engine import resume

    run = root / name
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes((root / "mid_epoch_crash.ckpt").read_bytes())
    with pytest.MonkeyPatch.context() as patch:
        for attribute, value in patches.items():
            patch.setattr(resume, attribute, value)
        return fit(root, run, ["ckpt_path=last"])


def test_without_the_rng_state_or_the_data_position_a_resume_would_differ(uninterrupted, mid_epoch):
    """The guards of the tests above: what each callback stores is needed for the exact resume."""
    root, (model_a, _) = uninterrupted
    from mtc.engine.resume import DataPosition

    class Forgetful(DataPosition):
        @property
        def state_key(self) -> str:
            return "DataPosition"

        def load_state_dict(self, state_dict):  # the data restart at the epoch's first batch
            super().load_state_dict({**state_dict, "batches_done": 0})

    for name, patches in (("no_rng", {"restore_rng_state": lambda state: None}),
                          ("no_position", {"DataPosition": Forgetful})):
        model, _ = resume_again(root, name, **patches)
        assert any(not torch.equal(value, model.state_dict()[key]) for key, value in model_a.state_dict().items()), name


def test_a_mid_epoch_resume_with_another_batch_size_is_refused_naming_it(uninterrupted, mid_epoch):
    """The skip is counted in batches: in batches of 3 the resume skipped the epoch's first 3 scenes,
    not the 2 trained on, and one of the 6 was not trained on in that epoch."""
    from mtc.engine.build import ConfigError

    root, _ = uninterrupted
    run = root / "other_batch_size"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes((root / "mid_epoch_crash.ckpt").read_bytes())
    (run / "status.json").write_text('{"status": "completed"}')  # an earlier run's
    with pytest.raises(ConfigError, match=r"after 1 of 3 batches of epoch 1.*data\.batch_size: batch size 3 "
                                          r"\(the checkpoint's: 2\)") as refused:
        fit(root, run, ["ckpt_path=last", "data.batch_size=3"])
    named = str(refused.value).split("where it stopped: ")[1].split(". Resume")[0]
    assert named == "data.batch_size: batch size 3 (the checkpoint's: 2)"  # only what differs
    assert not (run / "config.yaml").exists()  # refused before the fit, the run's files as they were
    assert (run / "status.json").read_text() == '{"status": "completed"}'


@pytest.mark.parametrize("validation", [1, 2])
def test_an_epoch_end_checkpoint_resumes_with_another_batch_size(uninterrupted, validation):
    """Killed as epoch 2 starts, resumed in batches of 1: epochs 2 and 3 in 6 steps each. Where not
    every epoch validates, Lightning writes the epoch checkpoint when a validation ends unless told
    otherwise (conf/callbacks: save_on_train_epoch_end), and resumes that one inside its epoch, at
    its batch counter (3 of the new size's 6 batches): DataPosition refuses it."""
    root, _ = uninterrupted
    name = f"epoch_end_validating_every_{validation}"
    every = [f"trainer.check_val_every_n_epoch={validation}", "trainer.max_epochs=4",
             "callbacks.step_checkpoint.every_n_train_steps=0"]
    with pytest.raises(Killed):  # last.ckpt: epoch 1's end
        fit(root, root / name, [*every, f"+callbacks.kill._target_={__name__}.KillAtStep",
                                f"+callbacks.kill.step={2 * STEPS_PER_EPOCH}"])
    crashed = torch.load(root / name / "checkpoints" / "last.ckpt", weights_only=True)
    assert crashed["global_step"] == 2 * STEPS_PER_EPOCH and crashed["callbacks"]["DataPosition"]["epoch_ended"]
    fit(root, root / name, [*every, "ckpt_path=last", "data.batch_size=1"])
    resumed = torch.load(root / name / "checkpoints" / "last.ckpt", weights_only=True)
    assert resumed["global_step"] == 2 * STEPS_PER_EPOCH + 2 * 6
    assert resumed["callbacks"]["DataPosition"]["order"]["batch_size"] == 1


def test_an_epoch_end_checkpoint_resumed_with_max_steps_is_refused(uninterrupted, epoch_end):
    """Lightning restarts an iteration-bounded fit at the stored epoch's end and counts that epoch
    twice: trainer.max_steps=9 (3 epochs of 3) resumed from epoch 0's end stopped at step 6."""
    from mtc.engine.build import ConfigError

    root, _ = uninterrupted
    run = root / "epoch_end_max_steps"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes((root / "epoch_end_crash.ckpt").read_bytes())
    with pytest.raises(ConfigError, match=r"written at the end of epoch 0, and Lightning resumes such a checkpoint "
                                          r"with trainer\.max_steps=9 by running that epoch's end again"):
        fit(root, run, ["ckpt_path=last", "trainer.max_steps=9"])
    assert not (run / "config.yaml").exists()


def test_data_position_says_an_epoch_ended_only_after_all_its_batches():
    """Lightning calls on_train_epoch_end also where trainer.max_steps stops a fit mid-epoch: that
    checkpoint is resumed inside the epoch, and its order must be checked."""
    position, _ = data_position_of(ORDER)
    trainer = SimpleNamespace(current_epoch=1, num_training_batches=3, world_size=1, datamodule=None)
    position.on_train_epoch_start(trainer, None)
    position.on_train_batch_end(trainer, None, None, None, 0)
    position.on_train_epoch_end(trainer, None)  # max_steps reached after 1 of 3 batches
    assert position.state_dict()["epoch_ended"] is False
    for batch_idx in (1, 2):
        position.on_train_batch_end(trainer, None, None, None, batch_idx)
    position.on_train_epoch_end(trainer, None)
    assert position.state_dict()["epoch_ended"] is True
    position.on_train_batch_end(trainer, None, None, None, 0)  # trained on after it: not ended any more
    assert position.state_dict()["epoch_ended"] is False


def data_position_of(order: dict, world_size: int = 1):
    """A DataPosition set up on a trainer whose DataModule draws ``order``; returns it and the
    resume_training calls it made."""
    from mtc.engine.resume import DataPosition

    calls = []
    datamodule = SimpleNamespace(training_order=lambda: dict(order),
                                 resume_training=lambda epoch, batches: calls.append((epoch, batches)))
    position = DataPosition()
    position.setup(SimpleNamespace(datamodule=datamodule, world_size=world_size, num_training_batches=3), None, "fit")
    return position, calls


ORDER = {"scenes": 6, "scene_ids_crc32": 12345, "seed": 7, "batch_size": 2}


@pytest.mark.parametrize("change, named", [({"seed": 8}, r"seed / data\.seed: seed 8 \(the checkpoint's: 7\)"),
                                           ({"scene_ids_crc32": 1}, "the training split: other scene ids"),
                                           ({"processes": 2}, r"trainer\.devices x trainer\.num_nodes: processes 2")])
def test_data_position_refuses_a_mid_epoch_resume_in_another_order(change, named):
    stored = {"epoch": 3, "batches_done": 1, "batches_in_epoch": 3, "order": {"processes": 1, **ORDER}}
    position, calls = data_position_of({**ORDER, **change}, world_size=change.get("processes", 1))
    from mtc.engine.build import ConfigError

    with pytest.raises(ConfigError, match=named):
        position.load_state_dict(stored)
    assert calls == []
    unchanged, calls = data_position_of(ORDER)
    unchanged.load_state_dict(stored)
    assert calls == [(3, 1)]


def test_data_position_refuses_another_order_where_lightning_resumes_inside_a_finished_epoch():
    """Every batch done, but written before the epoch's end (a step checkpoint on its last batch, or
    when a validation ended): Lightning resumes inside that epoch, at its batch counter."""
    from mtc.engine.build import ConfigError

    stored = {"epoch": 3, "batches_done": 3, "batches_in_epoch": 3, "epoch_ended": False,
              "order": {"processes": 1, **ORDER}}
    position, _ = data_position_of({**ORDER, "batch_size": 1})
    with pytest.raises(ConfigError, match=r"was written before epoch 3 ended \(after all its 3 batches: .*"
                                          r"Lightning resumes it inside that epoch.*data\.batch_size: batch size 1"):
        position.load_state_dict(stored)


def test_data_position_resumes_an_epoch_end_or_an_older_checkpoint_in_any_order():
    other = {**ORDER, "batch_size": 3, "seed": 1}
    for stored in ({"epoch": 3, "batches_done": 3, "batches_in_epoch": 3, "epoch_ended": True,
                    "order": {"processes": 1, **ORDER}},
                   {"epoch": 3, "batches_done": 1}):  # written before the epoch's end and order were kept
        position, calls = data_position_of(other)
        position.load_state_dict(stored)
        assert calls == [(3, stored["batches_done"])]
        assert position.state_dict() == {"epoch_ended": False, **stored}
        # The resumed run's order, taken when the fit starts (a resume inside an epoch gets no
        # on_train_epoch_start): its next checkpoint is checked against what it trains with.
        position.on_train_start(position._trainer, None)
        assert position.state_dict()["order"] == {"processes": 1, **other}
        assert position.state_dict()["batches_in_epoch"] == 3


def test_same_seed_same_metrics_other_seed_other_weights(uninterrupted):
    root, _ = uninterrupted
    model_a, figures_a = fit(root, root / "seed0_a", ["trainer.max_epochs=1"])
    model_b, figures_b = fit(root, root / "seed0_b", ["trainer.max_epochs=1"])
    model_c, _ = fit(root, root / "seed1", ["trainer.max_epochs=1", "seed=1"])
    assert same_figures(figures_a, figures_b)
    for key, value in model_a.state_dict().items():
        assert torch.equal(value, model_b.state_dict()[key]), key
    # Not the figures: after one epoch of this size both seeds may find nothing (every AP and AR 0).
    assert any(not torch.equal(value, model_c.state_dict()[key]) for key, value in model_a.state_dict().items())


def test_last_checkpoint_holds_the_weights_the_run_ends_with(tmp_path):
    """Validation every 2 epochs of 3, a step checkpoint every 2 of 9 steps: Lightning left last.ckpt
    at step 8, and mtc-eval of it gave other boxes than the run's own evaluation."""
    model, _ = fit(tmp_path, tmp_path / "run", ["trainer.max_epochs=3", "trainer.check_val_every_n_epoch=2"])
    checkpoint = torch.load(tmp_path / "run" / "checkpoints" / "last.ckpt", weights_only=True)
    assert checkpoint["global_step"] == 3 * STEPS_PER_EPOCH
    assert checkpoint["optimizer_states"] and checkpoint["loops"]   # the whole state, resumable
    final = model.state_dict()
    assert checkpoint["state_dict"].keys() == final.keys()
    for key, value in checkpoint["state_dict"].items():
        assert torch.equal(value, final[key]), key


def test_a_resume_on_a_machine_with_fewer_gpus_restores_the_streams_it_can(monkeypatch):
    """A checkpoint holds a CUDA random state per GPU its process saw; set_rng_state_all indexed
    past this machine's GPUs, an IndexError at the resumed run's first batch."""
    from mtc.engine import resume

    state = resume.collect_rng_state()
    state["torch_cuda"] = [torch.full((8,), index, dtype=torch.uint8) for index in range(4)]
    restored = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda value, device: restored.append((device, int(value[0]))))
    with pytest.warns(UserWarning, match="CUDA random streams of 4 GPUs and this machine has 2: those of GPUs 2-3 "
                                         "are not restored"):
        resume.restore_rng_state(state)
    assert restored == [(0, 0), (1, 1)]

"""Atomic checkpoint writes (AtomicCheckpointIO) and what build_trainer adds to every Trainer."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from mtc.engine.checkpoint_io import AtomicCheckpointIO, is_local_path


class Unpicklable:
    """Fails in the middle of torch.save, after the tensors before it were written."""

    def __reduce__(self):
        raise RuntimeError("cannot pickle this")


def checkpoint(value: float) -> dict:
    return {"state_dict": {"w": torch.full((1000,), value)}, "epoch": 1}


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != "last.ckpt")


def test_save_writes_a_weights_only_loadable_file_with_plain_permissions(tmp_path):
    target = tmp_path / "deep" / "folder" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint(checkpoint(1.0), target)
    loaded = torch.load(target, weights_only=True)
    assert torch.equal(loaded["state_dict"]["w"], torch.ones(1000)) and loaded["epoch"] == 1
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    assert leftovers(target.parent) == []
    AtomicCheckpointIO().save_checkpoint(checkpoint(2.0), f"file://{target}")
    assert torch.equal(torch.load(target, weights_only=True)["state_dict"]["w"], torch.full((1000,), 2.0))


def test_a_failed_save_leaves_the_previous_checkpoint_and_no_temporary_file(tmp_path):
    target = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint(checkpoint(1.0), target)
    good = target.read_bytes()
    with pytest.raises(RuntimeError, match="cannot pickle"):
        io.save_checkpoint({**checkpoint(2.0), "bad": Unpicklable()}, target)
    assert target.read_bytes() == good and leftovers(tmp_path) == []


def test_a_crash_while_writing_the_bytes_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    """The write itself dies half-way (disk full): the bytes went to the temporary file, which is
    removed; the target keeps the good checkpoint."""
    target = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint(checkpoint(1.0), target)
    good = target.read_bytes()
    real_save = torch.save

    def half_write(obj, stream, *args, **kwargs):
        real_save(obj, stream, *args, **kwargs)
        stream.truncate(100)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", half_write)
    with pytest.raises(OSError, match="No space left"):
        io.save_checkpoint(checkpoint(2.0), target)
    assert target.read_bytes() == good and leftovers(tmp_path) == []


def test_remote_paths_fall_back_to_lightnings_fsspec_write():
    import fsspec

    path = "memory://mtc-test/checkpoints/last.ckpt"
    assert not is_local_path(path)
    io = AtomicCheckpointIO()
    io.save_checkpoint(checkpoint(3.0), path)
    assert fsspec.filesystem("memory").exists("/mtc-test/checkpoints/last.ckpt")
    assert torch.equal(io.load_checkpoint(path, weights_only=True)["state_dict"]["w"], torch.full((1000,), 3.0))
    with pytest.raises(TypeError, match="storage_options"):
        io.save_checkpoint(checkpoint(3.0), path, storage_options={"x": 1})


# -- the trainer mtc builds ---------------------------------------------------------------------------
def compose_cfg(tmp_path: Path, overrides: list[str]):
    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        cfg = compose("train", overrides=["logger=none", "trainer.accelerator=cpu", *overrides],
                      return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(tmp_path)
        cfg.paths.output_dir = str(tmp_path / "run")
        cfg.hydra.runtime.output_dir = str(tmp_path / "run")
    HydraConfig.instance().set_config(cfg)
    return cfg


def test_build_trainer_installs_atomic_checkpoints_resume_callbacks_and_both_checkpoint_triggers(tmp_path):
    from pytorch_lightning.callbacks import ModelCheckpoint, RichProgressBar

    from mtc.engine.build import build_trainer
    from mtc.engine.resume import DataPosition, RNGState

    trainer = build_trainer(compose_cfg(tmp_path, ["callbacks.step_checkpoint.every_n_train_steps=7"]))
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    kinds = [type(c) for c in trainer.callbacks]
    assert RNGState in kinds and DataPosition in kinds and RichProgressBar in kinds
    checkpoints = [c for c in trainer.callbacks if isinstance(c, ModelCheckpoint)]
    assert sorted((c._every_n_epochs, c._every_n_train_steps) for c in checkpoints) == [(0, 7), (1, 0)]
    assert all(c.save_last and Path(c.dirpath) == tmp_path / "run" / "checkpoints" for c in checkpoints)


def test_build_trainer_keeps_the_users_plugins_and_drops_the_bar_when_switched_off(tmp_path):
    from pytorch_lightning.callbacks import ProgressBar
    from pytorch_lightning.plugins.io import TorchCheckpointIO

    from mtc.engine.build import build_trainer

    cfg = compose_cfg(tmp_path, ["trainer.enable_progress_bar=false"])
    trainer = build_trainer(cfg, plugins=[TorchCheckpointIO()])
    assert type(trainer.strategy.checkpoint_io) is TorchCheckpointIO
    assert not any(isinstance(c, ProgressBar) for c in trainer.callbacks)
    # A plugin that does not write checkpoints keeps them atomic (any plugin used to drop AtomicCheckpointIO).
    with open_dict(cfg):
        cfg.trainer.plugins = [{"_target_": "pytorch_lightning.plugins.precision.DoublePrecision"}]
        cfg.trainer.precision = None
    trainer = build_trainer(cfg)
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    assert type(trainer.strategy.precision_plugin).__name__ == "DoublePrecision"
    with open_dict(cfg):  # one plugin as a mapping, not a list (its merge with the list failed, naming no key)
        cfg.trainer.plugins = {"_target_": "pytorch_lightning.plugins.precision.DoublePrecision"}
    trainer = build_trainer(cfg)
    assert isinstance(trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    assert type(trainer.strategy.precision_plugin).__name__ == "DoublePrecision"


def test_cpu_ddp_with_sync_batchnorm_is_a_config_error(tmp_path):
    from mtc.engine.build import ConfigError, build_trainer

    cfg = compose_cfg(tmp_path, ["trainer=ddp", "trainer.accelerator=cpu"])
    assert cfg.trainer.strategy == "ddp" and cfg.trainer.sync_batchnorm and cfg.trainer.devices == 2
    with pytest.raises(ConfigError, match="trainer.sync_batchnorm=false"):
        build_trainer(cfg)


def assert_refused(stored: dict, cases: list[tuple[str, str]]) -> None:
    """Each override of ``cases`` is refused by config_from_checkpoint with a message matching its pattern."""
    from mtc.engine.build import ConfigError
    from mtc.engine.checkpoint import config_from_checkpoint

    for override, message in cases:
        with pytest.raises(ConfigError, match=message):
            config_from_checkpoint(stored, [override])


def test_overrides_change_stored_keys_and_plus_adds_a_key_newer_than_the_checkpoint():
    """A checkpoint's stored configuration predates options added to mtc later: ``+key=value`` adds
    one under an existing group (mtc-eval last.ckpt +proposer.network.proposal_head.eval_cluster_sampling=seed_fps);
    ``key=value`` changes only keys it has, and the errors say which form to use."""
    from mtc.engine.checkpoint import config_from_checkpoint

    stored = {"mtc_config": {"proposer": {"network": {"proposal_head": {"num_proposals": 256}}}, "seed": 0}}
    cfg = config_from_checkpoint(stored, ["+proposer.network.proposal_head.eval_cluster_sampling=seed_fps",
                                          "seed=3"])
    assert cfg.proposer.network.proposal_head == {"num_proposals": 256, "eval_cluster_sampling": "seed_fps"}
    assert cfg.seed == 3 and stored["mtc_config"]["seed"] == 0
    # A top-level key of mtc's that the checkpoint predates is added like any newer option.
    assert config_from_checkpoint(stored, ["+fill_uninitialized_memory=false"]).fill_uninitialized_memory is False
    assert_refused(stored, [
        ("proposer.network.proposal_head.radius=0.3",
         r"has no key 'proposer.network.proposal_head.radius'.*added with \+proposer.network.proposal_head.radius=\.\.\.$"),
        ("+seed=1", r"has 'seed' already \(change it with seed=\.\.\.\)$"),
        ("+voting.vote_factor=2", r"has no group 'voting' to add 'vote_factor' to$"),
        ("+seed.x=1", r"has no group 'seed' to add 'x' to$"),
        # mtc-eval CKPT +foo=bar evaluated the stored run with rc 0: nothing reads 'foo'
        ("+foo=bar", r"'foo' is none of mtc's top-level keys \(callbacks, .*viz\), so nothing would read it$"),
        ("+=1", r"is not of the form key=value$"),
    ])


def test_an_override_keeps_the_kind_of_value_the_stored_key_has():
    """The stored configuration has no schema: a group's settings replaced by a name, or a number by
    a word, failed later with "'str' object has no attribute 'stages'" and the like."""
    from mtc.engine.checkpoint import config_from_checkpoint

    stored = {"mtc_config": {"cascade": {"name": "3d3d", "recursions": 1}, "data": {"batch_size": 8, "root": None},
                             "proposer": {"nms_iou": 0.25, "flip": True, "points": [64, 32], "threshold": 0},
                             "eval": {"iou_thresholds": [0.25, 0.5]}}}
    cfg = config_from_checkpoint(stored, ["proposer.nms_iou=0", "data.root=/elsewhere", "data.batch_size=2",
                                          "proposer.points=[8,4]", "cascade.name=other",
                                          "proposer.threshold=0.05",      # stored as the int 0 a user typed
                                          "eval.iou_thresholds=null"])    # null switches a part off
    assert cfg.proposer.nms_iou == 0 and cfg.data.batch_size == 2 and cfg.proposer.points == [8, 4]
    assert cfg.proposer.threshold == 0.05 and cfg.eval.iou_thresholds is None
    assert_refused(stored, [
        ("cascade=3d", r"'cascade' is a group .* cannot be switched at evaluation; override its keys instead "
                       r"\(cascade\.<name>=\.\.\.\)$"),
        ("data.batch_size=abc", r"data.batch_size is a number in the checkpoint's configuration \(8\), got 'abc'$"),
        ("cascade.recursions=true", r"cascade.recursions is a number"),
        ("proposer.nms_iou=nan", r"proposer.nms_iou is a number in the checkpoint's configuration \(0.25\), got 'nan'$"),
        ("proposer.nms_iou=.nan", r"proposer.nms_iou must be a number, got NaN$"),
        ("proposer.flip=1", r"proposer.flip is true or false"),
        ("proposer.points=5", r"proposer.points is a list in the checkpoint's configuration \(\[64, 32\]\), got 5$"),
        ("proposer.points.x=1", r"^cannot apply override 'proposer.points.x=1': the checkpoint's configuration has no"),
    ])


def test_a_stored_configuration_may_instantiate_only_mtcs_own_classes(tmp_path, monkeypatch):
    """The stored configuration is rebuilt with instantiate: an edited one, still weights_only-safe,
    named numpy.savetxt and mtc-eval wrote a file of the checkpoint's choosing."""
    from mtc.engine.checkpoint import CheckpointError, configured_targets, read_checkpoint

    assert {"mtc.models.proposer.Proposer", "torch.optim.AdamW", "pytorch_lightning.Trainer"} <= configured_targets()
    stored = {"proposer": {"_target_": "mtc.models.proposer.Proposer",
                           "network": [{"_target_": "numpy.savetxt", "fname": "pwned.txt", "X": [1]}]},
              # Never built from a stored configuration: a run's own callbacks are not refused.
              "callbacks": {"mine": {"_target_": "mylab.callbacks.Mine"}}}
    path = tmp_path / "edited.ckpt"
    torch.save({"state_dict": {}, "mtc_config": stored}, path)
    with pytest.raises(CheckpointError, match=r"edited.ckpt: its stored configuration would instantiate "
                                              r"'numpy.savetxt' \(proposer.network.0._target_\)"):
        read_checkpoint(path)
    monkeypatch.setenv("MTC_TRUSTED_TARGETS", "mylab.models., numpy.savetxt")
    assert read_checkpoint(path)["mtc_config"] == stored
    monkeypatch.setenv("MTC_TRUSTED_TARGETS", "numpy.")
    assert read_checkpoint(path)
    monkeypatch.setenv("MTC_TRUSTED_TARGETS", "numpy.save")     # a name, not a prefix
    with pytest.raises(CheckpointError, match="numpy.savetxt"):
        read_checkpoint(path)
    # The recipe is built too: its optimizer is instantiated on a trial parameter.
    torch.save({"state_dict": {}, "mtc_config": {"recipe": {"optimizer": {"_target_": "os.system"}}}}, path)
    with pytest.raises(CheckpointError, match=r"'os.system' \(recipe.optimizer._target_\)"):
        read_checkpoint(path)


def test_a_model_whose_weights_a_checkpoint_brings_reads_no_pretrained_file(tmp_path):
    """mtc-eval, mtc-paint and a resumed run rebuild the model and then load the checkpoint: its
    pretrained weights were read (downloaded, for imagenet) only to be overwritten, and a file moved
    since stopped the evaluation."""
    from mtc.engine.build import ConfigError, build_model, compose_run

    cfg = compose_run(["cascade=3d2d", "seg3dto2d=deeplab_small",
                       f"seg3dto2d.network.backbone.pretrained={tmp_path / 'moved.pth'}"], tmp_path, tmp_path / "run")
    with pytest.raises(ConfigError, match="seg3dto2d: pretrained weights file .*moved.pth does not exist"):
        build_model(cfg)
    model = build_model(cfg, load_init_weights=False)
    assert model.mtc_config["seg3dto2d"]["network"]["backbone"]["pretrained"] == str(tmp_path / "moved.pth")


def test_a_runs_paths_are_stored_absolute(tmp_path, monkeypatch):
    """A relative data.root=mini was stored as typed: mtc-eval run from another folder did not find it."""
    from omegaconf import OmegaConf

    from mtc.engine.preflight import with_absolute_paths

    monkeypatch.chdir(tmp_path)
    cfg = OmegaConf.create({"data": {"root": "mini", "painter_cache_dir": None, "point_cache_dir": "/abs/cache"},
                            "proposer": {"ckpt": "runs/a/last.ckpt"}, "refiner": {"ckpt": None}})
    absolute = with_absolute_paths(cfg)
    assert absolute.data.root == str(tmp_path / "mini") and cfg.data.root == "mini"
    assert absolute.proposer.ckpt == str(tmp_path / "runs" / "a" / "last.ckpt")
    assert absolute.data.point_cache_dir == "/abs/cache" and absolute.data.painter_cache_dir is None
    assert with_absolute_paths(absolute) is absolute


def test_checked_device_says_why_a_device_cannot_run_here():
    from mtc.engine.machine import checked_device

    assert checked_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert checked_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="^not a torch device"):
        checked_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="^CUDA is not available here$"):
            checked_device("cuda:0")


def test_mtc_eval_evaluates_where_mtc_train_did(monkeypatch):
    """A trainer=cpu run on a machine with a GPU was evaluated again on CUDA by default, whose
    kernels sum in other orders than the CPU's: its table was not reproduced."""
    from omegaconf import OmegaConf

    from mtc.engine.machine import run_evaluation_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for accelerator, device in (("cpu", "cpu"), ("auto", "cuda"), ("gpu", "cuda")):
        assert run_evaluation_device(OmegaConf.create({"trainer": {"accelerator": accelerator}})).type == device
    assert run_evaluation_device(OmegaConf.create({})).type == "cuda"  # Lightning's default: auto
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert run_evaluation_device(OmegaConf.create({"trainer": {"accelerator": "gpu"}})).type == "cpu"


def test_mtc_eval_sets_the_runs_deterministic_mode(monkeypatch):
    """Lightning sets torch's deterministic mode for mtc-train's process, and on a GPU it switches mtc
    to its deterministic kernels: mtc-eval, with no Trainer, evaluated such a run with the others."""
    import os

    from omegaconf import OmegaConf

    from mtc.engine.machine import apply_run_torch_flags

    calls = []
    monkeypatch.setattr(torch, "use_deterministic_algorithms", lambda mode, **kwargs: calls.append((mode, kwargs)))
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", True)  # a value neither run sets: left as it was
    monkeypatch.setenv("CUBLAS_WORKSPACE_CONFIG", "")  # recorded, so that the variable set below is undone
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG")
    apply_run_torch_flags(OmegaConf.create({"trainer": {"deterministic": None, "benchmark": None}}))
    assert calls == [] and torch.backends.cudnn.benchmark is True and "CUBLAS_WORKSPACE_CONFIG" not in os.environ
    apply_run_torch_flags(OmegaConf.create({"trainer": {"deterministic": True}}))
    assert calls == [(True, {})] and torch.backends.cudnn.benchmark is False
    assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    apply_run_torch_flags(OmegaConf.create({"trainer": {"deterministic": "warn", "benchmark": True}}))
    assert calls[-1] == (True, {"warn_only": True}) and torch.backends.cudnn.benchmark is True


def test_another_painter_cache_named_for_a_checkpoint_brings_its_own_paint():
    """data.painter_source pins the paint of the run's own cache folder: conf/experiment/README's Table 8
    evaluation, ``mtc-eval CKPT data.painter_cache_dir=<another Painter's cache>``, was refused by it."""
    from mtc.engine.checkpoint import config_from_checkpoint

    stored = {"mtc_config": {"data": {"painter_cache_dir": "/runs/a/painter/painted", "painter_source": "Painter A"}}}
    assert config_from_checkpoint(stored, []).data.painter_source == "Painter A"
    assert config_from_checkpoint(stored, ["data.painter_cache_dir=/runs/a/painter/painted"]).data.painter_source \
        == "Painter A"
    assert config_from_checkpoint(stored, ["data.painter_cache_dir=/runs/b/painted"]).data.painter_source is None
    pinned = config_from_checkpoint(stored, ["data.painter_cache_dir=/runs/b/painted", "data.painter_source=Painter B"])
    assert pinned.data.painter_source == "Painter B"

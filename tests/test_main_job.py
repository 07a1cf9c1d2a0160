"""The main job (`make train` = `mtc-train` with the defaults) and the knobs it relies on: the default
configuration is the full cascade on the laptop budget, the Painter's own run takes `painter_run`'s
keys, and a Painter alone is evaluated once (its output never depends on the point sampling)."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_train_eval import TINY_2D, compose_train


def test_the_default_run_is_the_full_cascade_on_the_laptop_budget(tmp_path):
    cfg = compose_train(tmp_path, [])
    assert cfg.cascade.name == "2d3d2d3d" and cfg.cascade.painter
    assert cfg.data._target_.endswith("SyntheticDataModule")  # generated on first use
    assert cfg.recipe.name == "laptop" and cfg.trainer.max_epochs == 9
    assert max(cfg.recipe.scheduler.milestones) < cfg.trainer.max_epochs  # every lr step happens
    for stage in ("painter", "seg3dto2d"):
        assert cfg[stage].network.backbone.output_stride == 16  # deeplab_small
    # the presets keep the paper's 2D networks (output stride 8), whatever the default
    for preset in ("synthetic_table1", "paper_table1", "synthetic_benchmark"):
        preset_cfg = compose_train(tmp_path, [f"experiment={preset}"])
        assert preset_cfg.painter.network.backbone.output_stride == 8, preset
        assert preset_cfg.seg3dto2d.network.backbone.output_stride == 8, preset


def test_painter_run_replaces_keys_for_the_painters_own_run_only(tmp_path):
    from mtc.engine.pointpainting import painter_run_config

    cfg = compose_train(tmp_path, ["+painter_run.trainer.max_epochs=3",
                                   "+painter_run.recipe.scheduler.milestones=[2]"])
    painter = painter_run_config(cfg, tmp_path / "run" / "painter")
    assert painter.trainer.max_epochs == 3 and list(painter.recipe.scheduler.milestones) == [2]
    assert painter.cascade.stages == ["painter"] and painter.paths.output_dir == str(tmp_path / "run" / "painter")
    assert cfg.trainer.max_epochs == 9 and list(cfg.recipe.scheduler.milestones) == [8]  # the cascade's own
    plain = painter_run_config(compose_train(tmp_path, []), tmp_path / "p")
    assert plain.trainer.max_epochs == 9  # nothing given: the cascade's
    # The whole node at once, the form conf/train.yaml shows for the command line.
    whole = compose_train(tmp_path, ["+painter_run={trainer:{max_epochs:3},recipe:{scheduler:{milestones:[2]}}}"])
    assert whole.painter_run == cfg.painter_run


@pytest.mark.parametrize("override, key", [("+painter_run.trainer.max_epochs=ten", "max_epochs"),
                                           ("+painter_run.trainer.max_epoch=3", "max_epoch")])
def test_a_bad_painter_run_key_is_a_config_error_naming_it(tmp_path, override, key):
    from mtc.engine.build import ConfigError
    from mtc.engine.pointpainting import painter_run_config

    cfg = compose_train(tmp_path, [override])
    with pytest.raises(ConfigError, match=rf"painter_run.*{key}"):
        painter_run_config(cfg, tmp_path / "painter")


def test_a_painter_alone_is_evaluated_once_and_a_3d_cascade_once_per_seed(tmp_path):
    from mtc.engine.build import build_datamodule, build_model
    from mtc.engine.evaluate import depends_on_point_sampling, evaluate_model

    cfg = compose_train(tmp_path, TINY_2D + ["cascade=2d"])
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()
    painter = build_model(cfg)
    assert not depends_on_point_sampling(painter)
    result = evaluate_model(painter, datamodule, seeds=[3, 4, 5], device="cpu")
    assert result.seeds == (3,) and len(result.runs) == 1
    assert depends_on_point_sampling(build_model(compose_train(tmp_path, TINY_2D + ["cascade=3d2d"])))


def test_the_run_summary_names_what_landed_and_how_to_reproduce_it(tmp_path):
    import io
    import json

    from rich.console import Console

    from mtc.engine.report import print_run_summary

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(b"")
    (run / "evaluation" / "figures").mkdir(parents=True)
    (run / "evaluation" / "metrics.json").write_text(json.dumps({"mean": {
        "mAP": 0.0384, "AP@0.25": 0.152, "AP/bed@0.25": 0.9, "seg3dto2d/dl3/mIoU": 0.206,
        "seg3dto2d/dl3/IoU/bed": 0.5}}))
    out = io.StringIO()
    print_run_summary(run, 754.4, console=Console(file=out, width=80))
    text = out.getvalue()
    assert "finished in 12 min 34 s" in text
    assert "AP@0.25 15.2, mAP 3.8, seg3dto2d/dl3/mIoU 20.6" in text  # in %, per-class figures left out
    assert "bed" not in text and "painter run" not in text  # nothing that is not there
    assert "checkpoint   checkpoints/last.ckpt            (every stage's weights" in text  # and what it is
    assert "figures      evaluation/figures               (the paper's Fig. 4" in text
    assert f"mtc-eval {run.resolve() / 'checkpoints' / 'last.ckpt'}" in text
    assert "machine" not in text  # no status.json here
    (run / "status.json").write_text(json.dumps({"status": "completed", "machine": {
        "cpu": "AMD EPYC", "family": "23", "model": "1", "mhz": 1996, "cpus": 2, "torch": "2.14.1", "threads": 2}}))
    out = io.StringIO()
    print_run_summary(run, 754.4, console=Console(file=out, width=120))
    assert "machine      AMD EPYC (family 23 model 1, 1996 MHz), 2 CPUs, torch 2.14.1, 2 threads" in out.getvalue()
    assert "paint cache" not in out.getvalue()  # no config.yaml: nothing said about paint
    # A painted cascade that reused a Painter (painter.ckpt=) says which, and where its paint is.
    (run / "config.yaml").write_text("cascade: {painter: true}\npainter: {ckpt: /runs/p/checkpoints/last.ckpt}\n"
                                     "data: {painter_cache_dir: /data/mtc_painter/p_last}\n")
    out = io.StringIO()
    print_run_summary(run, 754.4, console=Console(file=out, width=200))
    assert "painter      /runs/p/checkpoints/last.ckpt" in out.getvalue() and "(reused: painter.ckpt=)" in out.getvalue()
    assert "paint cache  /data/mtc_painter/p_last" in out.getvalue()
    (run / "painter").mkdir()  # trained its own Painter: the painter run line says it
    out = io.StringIO()
    print_run_summary(run, 754.4, console=Console(file=out, width=200))
    assert "painter run  painter" in out.getvalue() and "paint cache" not in out.getvalue()


def test_the_machine_is_read_from_cpuinfo(tmp_path):
    from mtc.engine.machine import cpu_description, describe_machine, machine_summary

    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n"
                       "model name\t: AMD EPYC\ncpu MHz\t\t: 1996.249\n\nprocessor\t: 1\nmodel name\t: other\n")
    assert cpu_description(cpuinfo) == {"cpu": "AMD EPYC", "family": "23", "model": "1", "mhz": 1996}
    assert "cpu" in cpu_description(tmp_path / "absent")  # not Linux: platform's name
    assert machine_summary({"cpu": "Apple M2", "cpus": 8}) == "Apple M2, 8 CPUs"
    info = describe_machine()
    assert info["cpus"] >= 1 and info["threads"] >= 1 and info["torch"]

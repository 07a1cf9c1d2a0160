"""The real SUN RGB-D path of docs/sunrgbd.md, end to end, on the four real scenes of sunrgbd_mini.

The scenes are already in the converted layout (``mtc-data convert`` itself is tests/test_convert_official.py):
``mtc-data cache`` and ``mtc-data check`` on a copy, then ``mtc-train experiment=sunrgbd_paper_2d3d2d3d``
through the real entry point -- the paper preset of the full cascade, its Painter trained first, on
``data=sunrgbd_mini`` with tiny networks and images (tests/tiny_runs.py) and no pretrained weights --
then ``mtc-eval`` on its checkpoint, which must reproduce the run's table.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_runs import TINY_IMAGES, TINY_PROPOSER

# TINY_IMAGES' synthesis keys do not exist for real data; its image sizes do.
TINY_REAL = [*TINY_PROPOSER, *(o for o in TINY_IMAGES if not o.startswith("data.synthesize.")),
             "refiner=pointnet_small", "refiner.points_per_roi=32", "refiner.eval_points_per_roi=32",
             "seg3dto2d.fusion.points_per_proposal=64",
             "painter.network.backbone.pretrained=null", "seg3dto2d.network.backbone.pretrained=null",
             "trainer.accelerator=cpu", "trainer.max_epochs=2", "trainer.check_val_every_n_epoch=2",  # validates
             "trainer.enable_progress_bar=false",
             "trainer.enable_model_summary=false", "logger=none", "eval.seeds=[0,1]", "eval.pictures=1",
             "viz.num_scenes=1"]


@pytest.fixture(scope="module")
def prepared(sunrgbd_mini, tmp_path_factory) -> Path:
    """A writable copy of the four scenes, cached by ``mtc-data cache``."""
    import shutil

    from mtc.cli.data import main

    root = tmp_path_factory.mktemp("sunrgbd") / "sunrgbd_trainval"
    shutil.copytree(sunrgbd_mini, root)
    for path in [root, *root.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    assert main(["cache", str(root), "--workers", "1"]) == 0
    return root


@pytest.fixture(scope="module")
def trained(prepared, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("train") / "run"
    command = [sys.executable, "-m", "mtc.cli.train", "experiment=sunrgbd_paper_2d3d2d3d", "data=sunrgbd_mini",
               f"data.root={prepared}", *TINY_REAL, f"hydra.run.dir={run}"]
    result = subprocess.run(command, cwd=run.parent, env=dict(os.environ, HYDRA_FULL_ERROR="1"),
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-5000:]
    return run


def numbers(node) -> list:
    if isinstance(node, dict):
        return [x for value in node.values() for x in numbers(value)]
    if isinstance(node, list):
        return [x for value in node for x in numbers(value)]
    return [node] if isinstance(node, (int, float)) and not isinstance(node, bool) else []


def test_cache_and_check_accept_the_real_scenes(prepared, capsys):
    from mtc.cli.data import main

    assert sorted(p.name for p in (prepared / "mtc_cache" / "points").iterdir()) == \
        sorted([f"00000{i}.npy" for i in range(1, 5)] + [f"00000{i}.source.json" for i in range(1, 5)])
    assert len(list((prepared / "mtc_cache" / "maps_v2").glob("*.npz"))) == 4
    assert main(["check", str(prepared), "--workers", "1"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "2 train, 2 val, 4 good, 0 bad" in out and "4 scenes" in out and "out of date" not in out


def test_the_paper_cascade_trains_paints_and_evaluates(trained):
    assert (trained / "checkpoints" / "last.ckpt").is_file()
    assert (trained / "painter" / "checkpoints" / "last.ckpt").is_file()  # the Painter trained first
    assert len(list((trained / "painter" / "painted" / "probs").glob("*.npz"))) == 4  # both splits painted
    assert json.loads((trained / "status.json").read_text())["status"] == "completed"
    config = (trained / "config.yaml").read_text()
    assert "name: 2d3d2d3d" in config and "label_version: v2" in config
    for report in (trained / "evaluation", trained / "evaluation" / "variants" / "2d3d_x3"):
        table = json.loads((report / "table.json").read_text())
        values = numbers(table)
        assert values and all(math.isfinite(v) for v in values), report
        metrics = json.loads((report / "metrics.json").read_text())
        assert metrics["seeds"] == [0, 1] and 0.0 <= metrics["mean"]["mAP"] <= 1.0
        assert 0.0 <= metrics["mean"]["seg3dto2d/dl3+aux/mIoU"] <= 1.0


def test_mtc_eval_on_the_checkpoint_gives_the_same_table(trained, tmp_path):
    from mtc.cli.eval import main

    out = tmp_path / "eval"
    assert main([str(trained / "checkpoints" / "last.ckpt"), "eval.seeds=[0,1]", f"eval.output_dir={out}",
                 "eval.device=cpu", "eval.pictures=0", "viz.num_scenes=0"]) == 0
    again, before = (json.loads((folder / "table.json").read_text()) for folder in (out, trained / "evaluation"))
    again.pop("title", None), before.pop("title", None)  # the title names the checkpoint
    assert again == before
    assert json.loads((out / "metrics.json").read_text())["runs"] == \
        json.loads((trained / "evaluation" / "metrics.json").read_text())["runs"]

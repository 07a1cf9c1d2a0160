"""scripts/benchmark_cpu.sh: its two lanes run the 12 trainings into SWEEP_DIR/<cascade>_seed<S>, and a
rerun resumes: completed trainings are skipped, the others (failed, killed, unevaluated) start afresh.
Here with a stand-in mtc-train and mtc-report on PATH, which record their arguments and write a
status.json (and an evaluation), so the script's own logic is what is tested, in a second."""

from __future__ import annotations

import json
import os
import stat
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark_cpu.sh"

FAKE_TRAIN = r'''#!/usr/bin/env python3
import json, os, sys
from pathlib import Path
args = sys.argv[1:]
value = lambda key: next((a.split("=", 1)[1] for a in args if a.startswith(key + "=")), None)
folder = Path(value("hydra.run.dir") or Path(value("hydra.sweep.dir")) / value("hydra.sweep.subdir"))
folder.mkdir(parents=True, exist_ok=True)
with open(os.environ["CALLS"], "a") as calls:
    calls.write(json.dumps(args) + "\n")
failed = folder.name == os.environ.get("FAIL")
(folder / "status.json").write_text(json.dumps({"status": "failed" if failed else "completed"}, indent=2))
if not failed:
    (folder / "evaluation").mkdir(exist_ok=True)
    (folder / "evaluation" / "metrics.json").write_text("{}")
sys.exit(1 if failed else 0)
'''

FAKE_REPORT = '#!/usr/bin/env bash\necho "$@" > "$REPORTED"\n'

TRAININGS = {f"{cascade}_seed{seed}" for cascade in ("3d", "3d3d", "3d2d3d", "2d3d2d3d") for seed in (0, 1, 2)}


def _fake_tools(tmp_path: Path) -> dict:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in {"mtc-train": FAKE_TRAIN, "mtc-report": FAKE_REPORT}.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(stat.S_IRWXU)
    return dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", CALLS=str(tmp_path / "calls.jsonl"),
                REPORTED=str(tmp_path / "reported"))


def _trainings_run(tmp_path: Path) -> list[list[str]]:
    calls = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    (tmp_path / "calls.jsonl").unlink()
    return [call for call in calls if "-m" in call]


def test_the_lanes_run_every_training_once_then_a_rerun_only_redoes_the_unfinished(tmp_path):
    env, sweep = _fake_tools(tmp_path), tmp_path / "sweep"
    run = lambda **extra: subprocess.run(["bash", str(SCRIPT), str(sweep), "synthetic_benchmark_cpu_long",
                                          "recipe.optimizer.betas=[0.9,0.99]"],
                                         env=dict(env, **extra), capture_output=True, text=True, timeout=60)
    first = run(FAIL="3d3d_seed1")
    assert first.returncode == 1, first.stderr   # a failed training fails the script, after the others ran
    calls = _trainings_run(tmp_path)
    assert {call[-1].split("=", 1)[1] for call in calls} == TRAININGS and len(calls) == 12
    for call in calls:
        assert call[1] == "experiment=synthetic_benchmark_cpu_long" and "recipe.optimizer.betas=[0.9,0.99]" in call
        cascade, seed = call[-1].split("=", 1)[1].split("_seed")
        assert f"+experiment/rows/benchmark@_global_={cascade}" in call and f"seed={seed}" in call
    assert (tmp_path / "reported").read_text().split() == [str(sweep)]
    assert "3d3d_seed1: failed" in (sweep / "lane_a.log").read_text()

    # A killed training: its folder says running and holds a stale file, which must not survive.
    (sweep / "2d3d2d3d_seed0" / "status.json").write_text('{"status": "running"}')
    (sweep / "2d3d2d3d_seed0" / "stale.ckpt").write_text("x")
    # Completed by its status.json but without the evaluation mtc-report reads: trained again too.
    (sweep / "3d_seed2" / "evaluation" / "metrics.json").unlink()
    second = run()
    assert second.returncode == 0, second.stderr
    assert sorted(call[-1].split("=", 1)[1] for call in _trainings_run(tmp_path)) == [
        "2d3d2d3d_seed0", "3d3d_seed1", "3d_seed2"]
    assert not (sweep / "2d3d2d3d_seed0" / "stale.ckpt").exists()
    assert "3d_seed0: completed before, skipped" in (sweep / "lane_a.log").read_text()

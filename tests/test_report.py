"""mtc-report: reading multirun folders, the paper's statistics, paper columns, outputs and plots.

Fake sweeps are written from real ``summarize_runs(...).to_dict()`` results with known numbers; one
slow test runs a real 2-job multirun through ``python -m mtc.cli.train -m`` and reports it.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from mtc.evaluation.detection import PRCurve, evaluate_detections
from mtc.evaluation.repeated import summarize_runs
from mtc.report import (PAPER_TABLES, SweepError, build_rows, choose_paper_table, draw_pr_curves, load_pr_curves,
                        load_sweep, make_report, read_training_curves, report_table, save_pr_curves)

EVALS = 5
# Per training (seed 0..4): an offset of every figure; training 1 is the best (mean mAP highest).
OFFSETS = [0.02, 0.05, 0.01, 0.03, 0.04]
CONFIG_3D3D = {"cascade": {"name": "3d3d", "stages": ["proposer", "refiner"]}, "trainer": {"max_epochs": 40},
               "refiner": {"segmentation_stage": None, "eval_points_per_roi": 512, "fusion_train": "aux",
                           "fusion_test": "dl3+aux"}}
CONFIG_3D2D3D = {"cascade": {"name": "3d2d3d", "stages": ["proposer", "seg3dto2d", "refiner"]},
                 "trainer": {"max_epochs": 40}, "seg3dto2d": {"output_head": "dl3", "fusion": {"mode": "fuse"}},
                 "refiner": {"segmentation_stage": "seg3dto2d", "eval_points_per_roi": 512, "fusion_train": "aux",
                             "fusion_test": "dl3+aux"}}


def at_2048(config: dict) -> dict:
    """``config`` evaluated with Table 1's 2048 points per RoI, as the paper presets evaluate."""
    return {**config, "refiner": {**config["refiner"], "eval_points_per_roi": 2048}}


def detection_runs(base: float, offset: float) -> list[dict]:
    """EVALS evaluations whose mAP is base + offset + 0.001 * evaluation (others derived from it)."""
    runs = []
    for e in range(EVALS):
        value = base + offset + 0.001 * e * (1 + offset * 10)
        runs.append({"mAP": value, "AP@0.25": 2 * value, "AP@0.50": 1.5 * value, "AP@0.75": value / 4,
                     "AP@0.25/bed": math.nan})
    return runs


def write_job(root: Path, number: int, overrides: list[str], config: dict | None = None, runs=None,
              status: dict | None = None, variants: dict | None = None) -> Path:
    job = root / str(number)
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if config is not None:
        (job / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))   # mtc-train keeps the order
    if runs is not None:
        (job / "evaluation").mkdir()
        result = summarize_runs(runs, seeds=list(range(len(runs))))
        (job / "evaluation" / "metrics.json").write_text(json.dumps(result.to_dict()))
    for name, (variant_overrides, variant_runs) in (variants or {}).items():
        folder = job / "evaluation" / "variants" / name
        folder.mkdir(parents=True)
        (folder / "overrides.json").write_text(json.dumps(variant_overrides))
        (folder / "metrics.json").write_text(json.dumps(summarize_runs(variant_runs).to_dict()))
    if status is not None:
        (job / "status.json").write_text(json.dumps(status))
    return job


@pytest.fixture()
def table1_sweep(tmp_path: Path) -> Path:
    """Jobs 0-4: cascade=3d3d seeds 0-4; 5-9: cascade=3d2d3d; 10 failed (OOM); 11 corrupt metrics.json."""
    root = tmp_path / "sweep"
    for seed, offset in enumerate(OFFSETS):
        write_job(root, seed, ["cascade=3d3d", f"seed={seed}"], at_2048(CONFIG_3D3D), detection_runs(0.20, offset),
                  status={"status": "completed", "error": "", "seconds": 12.5})
    for seed, offset in enumerate(OFFSETS[::-1]):   # here training 3 is the best (offset 0.05)
        runs = detection_runs(0.30, offset)
        for e, run in enumerate(runs):
            run["seg3dto2d/dl3/mIoU"] = 0.40 + offset
            run["seg3dto2d/dl3+aux/mIoU"] = 0.45 + offset + 0.002 * e
        write_job(root, 5 + seed, ["cascade=3d2d3d", f"seed={seed}"], at_2048(CONFIG_3D2D3D), runs)
    write_job(root, 10, ["cascade=2d3d2d3d", "seed=0"], status={"status": "failed", "seconds": 3.0,
                                                                 "error": "torch.OutOfMemoryError: CUDA out of memory"})
    broken = write_job(root, 11, ["cascade=2d3d_x3", "seed=0"], at_2048(CONFIG_3D3D), detection_runs(0.1, 0.0))
    (broken / "evaluation" / "metrics.json").write_text('{"seeds": [0, 1], "mean": {')
    return root


def all_values(offsets, base, key="mAP"):
    return np.array([run[key] for offset in offsets for run in detection_runs(base, offset)])


def test_reads_jobs_statuses_and_errors(table1_sweep):
    sweep = load_sweep(table1_sweep)
    assert [job.name for job in sweep.jobs] == [str(n) for n in range(12)]
    assert len(sweep.by_status("completed")) == 10
    assert sweep.jobs[0].overrides == {"cascade": "3d3d", "seed": "0"} and sweep.jobs[0].seconds == 12.5
    failed, broken = sweep.jobs[10], sweep.jobs[11]
    assert failed.status == "failed" and "out of memory" in failed.error and failed.metrics is None
    assert broken.status == "broken" and str(broken.path / "evaluation" / "metrics.json") in broken.error


def test_a_job_trained_with_evaluate_false_is_incomplete_not_broken(table1_sweep):
    """Its status.json says completed and it has no metrics.json, by design (it was "broken")."""
    write_job(table1_sweep, 12, ["seed=5"], {**CONFIG_3D3D, "evaluate": False}, status={"status": "completed"})
    write_job(table1_sweep, 13, ["seed=6"], CONFIG_3D3D, status={"status": "completed"})
    jobs = {job.name: job for job in load_sweep(table1_sweep).jobs}
    assert jobs["12"].status == "incomplete" and "trained with evaluate=false" in jobs["12"].error
    assert f"checkpoints/last.ckpt eval.output_dir={table1_sweep / '12' / 'evaluation'} writes" in jobs["12"].error
    assert jobs["13"].status == "broken" and "status.json says completed but" in jobs["13"].error


def test_a_job_with_a_nan_headline_is_broken_and_named(table1_sweep):
    """A NaN mAP ranked nothing and blanked the pooled columns, rc 0, no job named."""
    runs = detection_runs(0.2, 0.0)
    runs[1]["mAP"] = float("nan")
    job = write_job(table1_sweep, 12, ["cascade=3d3d", "seed=9"], CONFIG_3D3D, runs, status={"status": "completed"})
    loaded = {j.name: j for j in load_sweep(table1_sweep).jobs}["12"]
    assert loaded.status == "broken"
    assert loaded.error == f"{job / 'evaluation' / 'metrics.json'}: mAP is NaN in evaluation 2 of {len(runs)}"
    row = build_rows(load_sweep(table1_sweep))[0]
    assert "12" not in row.jobs and not math.isnan(row.all.mean["mAP"])


def test_failures_json_fills_in_jobs_without_a_record(table1_sweep):
    (table1_sweep / "12" / ".hydra").mkdir(parents=True)   # started, no status.json, no evaluation
    (table1_sweep / "failures.json").write_text(json.dumps([
        {"job": 12, "overrides": ["seed=1"], "error": "RuntimeError: killed"},
        {"job": 13, "overrides": ["cascade=3d", "seed=2"], "error": "ConfigError: bad override"},
        {"job": 0, "error": "stale entry"}]))                 # job 0's status.json says completed
    jobs = {job.name: job for job in load_sweep(table1_sweep).jobs}
    assert jobs["12"].status == "failed" and jobs["12"].error == "RuntimeError: killed"
    assert jobs["13"].status == "failed" and jobs["13"].overrides == {"cascade": "3d", "seed": "2"}
    assert jobs["0"].status == "completed"
    assert list(jobs)[-2:] == ["12", "13"]
    (table1_sweep / "failures.json").write_text("[{")       # torn: the per-job records still stand
    assert len(load_sweep(table1_sweep).by_status("failed")) == 1


def test_statistics_are_the_papers_best_of_trainings_and_all_evaluations(table1_sweep):
    rows = build_rows(load_sweep(table1_sweep))
    assert [row.setting for row in rows] == [{"cascade": "3d3d"}, {"cascade": "3d2d3d"}]
    first, second = rows
    assert first.jobs == ("0", "1", "2", "3", "4") and second.jobs == ("5", "6", "7", "8", "9")
    # All 25 evaluations, sample std.
    expected = all_values(OFFSETS, 0.20)
    assert len(first.all.runs) == 25
    assert first.all.mean["mAP"] == pytest.approx(expected.mean())
    assert first.all.std["mAP"] == pytest.approx(expected.std(ddof=1))
    assert first.all.mean["AP@0.25"] == pytest.approx(2 * expected.mean())
    assert math.isnan(first.all.mean["AP@0.25/bed"])
    # The best training: highest mean mAP over its own 5 evaluations, with its own mean ± std.
    assert first.best_job == "1" and first.headline == "mAP"
    best = np.array([run["mAP"] for run in detection_runs(0.20, OFFSETS[1])])
    assert first.best.mean["mAP"] == pytest.approx(best.mean())
    assert first.best.std["mAP"] == pytest.approx(best.std(ddof=1))
    assert second.best_job == "8"   # seed 3 of the reversed offsets
    # The 2D column is the head the Refiner fuses at test time (dl3+aux), not the stage's output head.
    assert second.segmentation == {"seg3dto2d": "seg3dto2d/dl3+aux/mIoU"}
    # The spread between trainings: one value per training, its own mean.
    means = np.array([np.mean([run["mAP"] for run in detection_runs(0.20, offset)]) for offset in OFFSETS])
    assert first.trainings.seeds == first.jobs
    assert first.trainings.mean["mAP"] == pytest.approx(means.mean())
    assert first.trainings.std["mAP"] == pytest.approx(means.std(ddof=1))
    assert first.trainings.std["mAP"] > first.best.std["mAP"]   # the offsets differ more than the evaluations


def test_grouping_options(table1_sweep):
    sweep = load_sweep(table1_sweep)
    # Ignoring nothing: every training is its own setting.
    assert len(build_rows(sweep, ignored_keys=())) == 10
    # Grouping by a config key puts both cascades in one row per max_epochs value.
    rows = build_rows(sweep, group_by=["trainer.max_epochs"])
    assert len(rows) == 1 and rows[0].setting == {"trainer.max_epochs": "40"} and len(rows[0].all.runs) == 50
    # A key no job has (a typo) made one "?" row of every job.
    with pytest.raises(ValueError, match="--group-by trainer.max_epoch: no job has this key"):
        build_rows(sweep, group_by=["trainer.max_epoch"])


def test_report_files_paper_columns_and_failed_jobs(table1_sweep):
    report = make_report(table1_sweep)
    assert report.paper is not None and report.paper.section == "table1_sota"
    folder = table1_sweep / "report"
    with (folder / "report.csv").open() as stream:
        lines = list(csv.DictReader(stream))
    assert [line["setting"] for line in lines] == ["cascade=3d3d", "cascade=3d2d3d"]
    best = np.array([run["mAP"] for run in detection_runs(0.20, OFFSETS[1])])
    assert float(lines[0]["best mAP mean"]) == pytest.approx(100 * best.mean(), abs=1e-4)
    assert float(lines[0]["all mAP std"]) == pytest.approx(100 * all_values(OFFSETS, 0.20).std(ddof=1), abs=1e-4)
    assert lines[0]["paper best mAP"] == "29.8000" and lines[0]["paper mAP"] == "29.4000"
    assert lines[1]["paper best AP@0.25"] == "64.6000" and "paper mAP std" not in lines[0]
    assert lines[0]["best seg3dto2d mIoU mean"] == "" and lines[1]["best seg3dto2d mIoU mean"] != ""
    assert lines[0]["trainings"] == "5" and lines[0]["evaluations"] == "25" and lines[0]["best_job"] == "1"

    markdown = (folder / "report.md").read_text()
    assert f"{100 * best.mean():.1f} ± {100 * best.std(ddof=1):.1f}" in markdown
    assert "| cascade=3d3d |" in markdown and "paper best mAP" in markdown
    assert "job 10" in markdown and "CUDA out of memory" in markdown and "**failed**" in markdown
    assert "job 11" in markdown and "**broken**" in markdown

    data = json.loads((folder / "report.json").read_text(),
                      parse_constant=lambda name: pytest.fail(f"{name} in strict JSON"))
    assert data["paper_table"] == "table1_sota"
    assert data["rows"][0]["best_job"] == "1" and data["rows"][0]["all"]["mean"]["AP@0.25/bed"] is None
    assert {job["name"]: job["status"] for job in data["jobs"]}["10"] == "failed"


def write_training_log(job: Path, rows: list[dict], folder: str = "") -> None:
    path = job / folder / "csv" / "version_0" / "metrics.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = sorted({key for row in rows for key in row})
    with path.open("w", newline="") as stream:
        writer = csv.DictWriter(stream, columns)
        writer.writeheader()
        writer.writerows(rows)


def test_the_report_has_the_spread_between_trainings_the_2d_train_val_gap_and_refinement(table1_sweep):
    train_miou = {}
    for number, offset in zip(range(5, 10), OFFSETS[::-1]):
        train_miou[number] = 0.60 + offset
        write_training_log(table1_sweep / str(number), [
            {"epoch": 0, "step": 9, "train/seg3dto2d/dl3/mIoU": 0.1},          # an earlier epoch: not the one read
            {"epoch": 1, "step": 19, "train/seg3dto2d/dl3/mIoU": train_miou[number]},
            {"epoch": 1, "step": 19, "val/seg3dto2d/dl3/mIoU": 0.3}])
    for number in range(5):   # 3d3d: the Refiner gains 0.01 + 0.01 * number over its proposals
        write_training_log(table1_sweep / str(number), [
            {"epoch": 0, "step": 9, "val/proposer/mAP": 0.5, "val/refiner/mAP": 0.1},   # an earlier epoch
            {"epoch": 1, "step": 19, "val/proposer/mAP": 0.20, "val/refiner/mAP": 0.21 + 0.01 * number}])
    (table1_sweep / "12" / ".hydra").mkdir(parents=True)   # a job still running, half evaluated
    write_job(table1_sweep, 13, ["cascade=3d", "seed=0"], CONFIG_3D3D, detection_runs(0.1, 0.0),
              status={"status": "running", "started": "2026-12-13T22:00:00"})
    report = make_report(table1_sweep)
    assert "13" not in {job for row in report.rows for job in row.jobs}
    markdown = (table1_sweep / "report" / "report.md").read_text()
    assert "trainings mAP" in markdown and "the trainings' means" in markdown
    assert "job 13" in markdown and "running since 2026-12-13T22:00:00" in markdown

    train = np.array([train_miou[n] for n in range(5, 10)])
    val = np.array([np.mean([0.40 + offset] * EVALS) for offset in OFFSETS[::-1]])
    gap = train - val
    assert (f"| cascade=3d2d3d | seg3dto2d | dl3 | 5 | {100 * train.mean():.1f} ± {100 * train.std(ddof=1):.1f} | "
            f"training batches (last epoch) | {100 * val.mean():.1f} ± {100 * val.std(ddof=1):.1f} | {100 * gap.mean():.1f} ± "
            f"{100 * gap.std(ddof=1):.1f} |") in markdown
    gaps = json.loads((table1_sweep / "report" / "report.json").read_text())["train_val_gaps"]
    assert [(g["setting"], g["stage"], g["head"]) for g in gaps] == [("cascade=3d2d3d", "seg3dto2d", "dl3")]
    assert gaps[0]["gap"][0] == pytest.approx(gap.mean())
    assert gaps[0]["train_source"] == "training batches (last epoch)"
    refiner = 0.21 + 0.01 * np.arange(5)
    assert (f"| cascade=3d3d | mAP | 5 | 20.0 ± 0.0 | {100 * refiner.mean():.1f} ± {100 * refiner.std(ddof=1):.1f} | "
            f"{100 * (refiner - 0.2).mean():.1f} ± {100 * refiner.std(ddof=1):.1f} |") in markdown
    refinement = json.loads((table1_sweep / "report" / "report.json").read_text())["refinement"]
    assert [(r["setting"], r["metric"]) for r in refinement] == [("cascade=3d3d", "mAP")]   # 3d2d3d logged none


def test_one_jobs_unreadable_training_log_leaves_the_report_written(table1_sweep, capsys):
    """read_training_curves refuses a malformed CSV; that used to abort the whole report, unwritten."""
    for number in range(5):
        write_training_log(table1_sweep / str(number), [
            {"epoch": 1, "step": 19, "val/proposer/mAP": 0.20, "val/refiner/mAP": 0.21 + 0.01 * number}])
    bad = table1_sweep / "2" / "csv" / "version_0" / "metrics.csv"
    bad.write_text("epoch,step\nx,1\n")
    (table1_sweep / "7" / "evaluation" / "train_split").mkdir(parents=True)
    (table1_sweep / "7" / "evaluation" / "train_split" / "metrics.json").write_text('{"seeds": [0], "mean": {')
    report = make_report(table1_sweep)
    assert len(report.rows[0].jobs) == 5   # the evaluations of all five trainings still count
    markdown = (table1_sweep / "report" / "report.md").read_text()
    assert "**Files left out**" in markdown and f"{bad}: cannot read the training log" in markdown
    assert "7/evaluation/train_split/metrics.json" in markdown
    # The Refiner's gain needs every training's log: left out, as for a training that logged none.
    assert json.loads((table1_sweep / "report" / "report.json").read_text())["refinement"] == []
    assert f"left out: {bad}" in capsys.readouterr().out


def test_the_report_breaks_ap_down_per_class_next_to_the_papers_rows(tmp_path, monkeypatch):
    """Per-class AP@0.25 / AP@0.50: mean ± std over trainings of each training's mean; the paper's
    per-class row of the same cascade (Table 1's breakdown) under it."""
    desk = {0: [0.10, 0.20], 1: [0.30, 0.40]}   # per training: its evaluations' AP@0.25/desk
    for seed, values in desk.items():
        runs = [{"mAP": 0.1, "AP@0.25": 0.2, "AP@0.50": 0.1, "AP@0.25/desk": value, "AP@0.25/bed": 0.5,
                 "AP@0.50/desk": value / 2, "AP@0.50/bed": 0.25} for value in values]
        write_job(tmp_path, seed, ["cascade=3d3d", f"seed={seed}"], at_2048(CONFIG_3D3D), runs)
    write_job(tmp_path, 2, ["cascade=3d", "seed=0"], {**CONFIG_3D3D, "cascade": {"name": "3d", "stages": ["proposer"]}},
              [{"mAP": 0.05, "AP@0.25": 0.1, "AP@0.50": 0.05, "AP@0.25/desk": 0.05, "AP@0.25/bed": 0.4}])
    monkeypatch.chdir(tmp_path)   # `mtc-report .`: the title names the folder, not ""
    report = make_report(".")
    markdown = (report.folder / "report.md").read_text()
    assert markdown.startswith(f"**sweep {tmp_path.name}: ")
    means = np.array([np.mean(v) for v in desk.values()])
    assert "**Per-class AP@0.25, mean ± std over trainings**" in markdown
    assert "| setting | trainings | desk | bed |" in markdown   # the evaluation's class order
    assert f"| cascade=3d3d | 2 | {100 * means.mean():.1f} ± {100 * means.std(ddof=1):.1f} | 50.0 ± 0.0 |" in markdown
    # per_class_ap25 of the published 3d3d, its best model, after the row's own best training (the mean over
    # its evaluations; both trainings' mAP is 0.1, so the first, job 0)
    assert (f"| best training (cascade=3d3d: job 0) | 1 | {100 * means[0]:.1f} | 50.0 |\n"
            "| paper, best model (cascade=3d3d) | | 25.5 | 83.9 |") in markdown
    assert "| cascade=3d | 1 | 5.0 | 40.0 |" in markdown   # one training: no std; the paper has no 3d row
    assert "paper, best model (cascade=3d)" not in markdown and "(cascade=3d: job" not in markdown
    per_class = json.loads((report.folder / "report.json").read_text())["per_class"]
    assert [(c["setting"], c["threshold"]) for c in per_class] == [
        ("cascade=3d3d", "AP@0.25"), ("cascade=3d", "AP@0.25"), ("cascade=3d3d", "AP@0.50")]
    assert per_class[0]["values"]["desk"]["mean"] == pytest.approx(means.mean())
    assert per_class[0]["paper"]["bed"] == 83.9 and per_class[1]["paper"] is None


def test_a_painted_cascade_reports_its_painter_runs_figures_and_gap(tmp_path):
    root = tmp_path / "sweep"
    config = {"cascade": {"name": "2d3d2d3d", "stages": ["proposer", "seg3dto2d", "refiner"], "painter": True}}
    for seed in range(2):
        job = write_job(root, seed, ["cascade=2d3d2d3d", f"seed={seed}"], config, detection_runs(0.2, 0.0),
                        status={"status": "completed", "seconds": 60.0 * (seed + 1)})
        # The Painter's own run was evaluated once, by itself (mtc.engine.pointpainting).
        (job / "painter" / "evaluation").mkdir(parents=True)
        (job / "painter" / "evaluation" / "metrics.json").write_text(json.dumps(summarize_runs(
            [{"painter/dl3/mIoU": 0.3, "painter/aux/mIoU": 0.2, "mAP": 0.9}]).to_dict()))
        write_training_log(job, [{"epoch": 3, "step": 9, "train/painter/dl3/mIoU": 0.9}])   # not the Painter's run
        write_training_log(job, [{"epoch": 3, "step": 9, "train/painter/dl3/mIoU": 0.4 + 0.1 * seed,
                                  "train/painter/aux/mIoU": 0.25}], folder="painter")
    report = make_report(root)
    (row,) = report.rows
    assert row.all.mean["painter/dl3/mIoU"] == pytest.approx(0.3) and len(row.all.runs) == 2 * EVALS
    assert row.all.mean["mAP"] == pytest.approx(np.mean([r["mAP"] for r in detection_runs(0.2, 0.0)]))  # the cascade's
    assert row.segmentation == {"painter": "painter/dl3/mIoU"}
    markdown = (root / "report" / "report.md").read_text()
    assert "best painter mIoU" in markdown
    # One setting: its label is "all jobs" (nothing varies but the seed).
    batches = "training batches (last epoch)"
    assert f"| all jobs | painter | dl3 | 2 | 45.0 ± 7.1 | {batches} | 30.0 ± 0.0 | 15.0 ± 7.1 |" in markdown
    assert f"| all jobs | painter | aux | 2 | 25.0 ± 0.0 | {batches} | 20.0 ± 0.0 | 5.0 ± 0.0 |" in markdown
    assert "1.5 min per job" in markdown


def write_train_split(folder: Path, mean: dict[str, float]) -> None:
    """An evaluation of the training split (eval.train_split: one pass) in ``folder``/evaluation/train_split."""
    path = folder / "evaluation" / "train_split" / "metrics.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summarize_runs([mean]).to_dict()))


def test_the_gap_reads_the_train_split_evaluation_where_every_training_has_one(tmp_path):
    """Table 2's train side: the evaluation of the training split (eval mode) wins over the training
    batches' logged mIoU, for the cascade's 2D stage and for a painted cascade's Painter run; a setting
    where one training lacks it falls back to the logs for all its trainings, never a mix."""
    root = tmp_path / "sweep"
    config = {"cascade": {"name": "2d3d2d3d", "stages": ["proposer", "seg3dto2d", "refiner"], "painter": True}}
    for seed in range(2):
        runs = [{**run, "seg3dto2d/dl3/mIoU": 0.40, "seg3dto2d/aux/mIoU": 0.30} for run in detection_runs(0.2, 0.0)]
        job = write_job(root, seed, ["cascade=2d3d2d3d", f"seed={seed}"], config, runs)
        (job / "painter" / "evaluation").mkdir(parents=True)
        (job / "painter" / "evaluation" / "metrics.json").write_text(json.dumps(summarize_runs(
            [{"painter/dl3/mIoU": 0.3}]).to_dict()))
        write_training_log(job, [{"epoch": 3, "step": 9, "train/seg3dto2d/dl3/mIoU": 0.99,
                                  "train/seg3dto2d/aux/mIoU": 0.98}])
        write_training_log(job, [{"epoch": 3, "step": 9, "train/painter/dl3/mIoU": 0.97}], folder="painter")
        write_train_split(job, {"seg3dto2d/dl3/mIoU": 0.80 + 0.1 * seed, "mAP": 0.5})   # no aux: the logs' for aux
        write_train_split(job / "painter", {"painter/dl3/mIoU": 0.60})
    make_report(root)
    gaps = {(g["stage"], g["head"]): g for g in json.loads((root / "report" / "report.json").read_text())["train_val_gaps"]}
    assert gaps[("seg3dto2d", "dl3")]["train_source"] == "train split (eval mode)"
    assert gaps[("seg3dto2d", "dl3")]["train"][0] == pytest.approx(0.85)
    assert gaps[("seg3dto2d", "dl3")]["gap"][0] == pytest.approx(0.45)
    assert gaps[("seg3dto2d", "aux")]["train_source"] == "training batches (last epoch)"
    assert gaps[("seg3dto2d", "aux")]["train"][0] == pytest.approx(0.98)
    assert gaps[("painter", "dl3")]["train_source"] == "train split (eval mode)"
    assert gaps[("painter", "dl3")]["train"] == pytest.approx([0.60, 0.0])
    markdown = (root / "report" / "report.md").read_text()
    assert "| all jobs | seg3dto2d | dl3 | 2 | 85.0 ± 7.1 | train split (eval mode) | 40.0 ± 0.0 | 45.0 ± 7.1 |" in markdown

    (root / "1" / "evaluation" / "train_split" / "metrics.json").unlink()   # one training without it
    make_report(root)
    gaps = {(g["stage"], g["head"]): g for g in json.loads((root / "report" / "report.json").read_text())["train_val_gaps"]}
    assert gaps[("seg3dto2d", "dl3")]["train_source"] == "training batches (last epoch)"
    assert gaps[("seg3dto2d", "dl3")]["train"][0] == pytest.approx(0.99)


def test_variants_make_rows_and_match_table_4(tmp_path):
    root = tmp_path / "sweep"
    for seed, offset in enumerate(OFFSETS[:2]):
        runs = [{**run, "seg3dto2d/dl3+aux/mIoU": 0.5} for run in detection_runs(0.3, offset)]
        more = [{**run, "seg3dto2d/dl3+aux/mIoU": 0.6} for run in detection_runs(0.4, offset)]
        write_job(root, seed, ["cascade=3d2d3d", f"seed={seed}"], CONFIG_3D2D3D, runs,
                  variants={"points_1024": (["refiner.eval_points_per_roi=1024"], more)})
    report = make_report(root)
    assert report.paper is not None and report.paper.section == "table4_points_per_roi"
    table = report_table(report.rows, report.paper)
    assert table.rows == ("all jobs", "all jobs · points_1024")   # nothing but the variant varies
    paper_map = table.columns.index("paper mAP")
    assert [row[paper_map].mean for row in table.cells] == pytest.approx([0.3109, 0.3135])
    # as Table 4 publishes them, two decimals (at one, 31.09 / 31.35 read 31.1 / 31.4, and Table 6's
    # 31.79 / 31.80 one number)
    assert [row[paper_map] for row in table.formatted()] == ["31.09", "31.35"]
    assert table.cells[1][table.columns.index("paper 2D mIoU")].mean == pytest.approx(0.5135)
    variant = report.rows[1]
    assert variant.all.mean["mAP"] == pytest.approx(all_values(OFFSETS[:2], 0.4).mean())
    assert variant.config["refiner"]["eval_points_per_roi"] == 1024


def test_a_variant_row_of_fewer_trainings_or_of_two_variants_is_said(tmp_path):
    """A variant row averaged the jobs that had evaluated it, without a word: with job 0 lacking it,
    its gain over the base row was measured on other trainings than the base row's."""
    root = tmp_path / "sweep"
    for seed, offset in enumerate(OFFSETS[:3]):
        variants = {} if seed == 0 else {"points_1024": ([f"refiner.eval_points_per_roi={1024 if seed == 1 else 2048}"],
                                                         detection_runs(0.3, offset))}
        write_job(root, seed, ["cascade=3d2d3d", f"seed={seed}"], CONFIG_3D2D3D, detection_runs(0.3, offset),
                  variants=variants)
    report = make_report(root)
    variant = report.rows[1]
    assert variant.jobs == ("1", "2") and variant.jobs_without_variant == ("0",)
    assert variant.other_variant_overrides == (("refiner.eval_points_per_roi=2048",),)
    markdown = (report.folder / "report.md").read_text()
    assert ("- row all jobs · points_1024: job(s) 0 have no evaluation/variants/points_1024/: **its figures are of 2 "
            "of the setting's 3 trainings**, the base row's of all") in markdown
    assert ("the jobs evaluated variant points_1024 with **different overrides** (refiner.eval_points_per_roi=1024; "
            "refiner.eval_points_per_roi=2048)") in markdown
    assert report.rows[0].jobs_without_variant == () and "row all jobs:" not in markdown


def test_the_experiment_name_picks_its_table_and_unknown_settings_get_none():
    painted = {"cascade": {"name": "2d3d2d3d", "stages": ["proposer", "seg3dto2d", "refiner"], "painter": True,
                           "recursions": 2}, "refiner": {"eval_points_per_roi": 2048}}
    assert choose_paper_table([(painted, None)], ["cascade.recursions"]).section == "table6_recursion"
    one = {**painted, "cascade": {**painted["cascade"], "recursions": 1}}
    assert choose_paper_table([(one, None)]).section == "table1_sota"
    assert choose_paper_table([(one, None)], experiment="table6_recursion_synthetic").section == "table6_recursion"
    assert choose_paper_table([({"cascade": {"name": "mine", "stages": ["proposer"]}}, None)]) is None
    assert {table.section for table in PAPER_TABLES} >= {"table1_sota", "table4_points_per_roi", "table8_first_2d_backbone"}
    # Matched by its facets, a configuration must be evaluated as the table's figures were: Table 1 with 2048
    # points per RoI. At the default 512 a 3d2d3d sweep was set beside Table 1's 31.5 mAP, not its own 31.09.
    plain = {"cascade": {"name": "3d2d3d", "stages": ["proposer", "seg3dto2d", "refiner"]},
             "refiner": {"eval_points_per_roi": 512, "segmentation_stage": "seg3dto2d", "fusion_train": "aux",
                         "fusion_test": "dl3+aux"}}
    assert choose_paper_table([(plain, None)]).lookup(plain)["mAP"].mean == 31.09   # Table 2's or 4's 512 figure
    table1 = [t for t in PAPER_TABLES if t.section == "table1_sota"][0]
    assert table1.lookup(plain) is None and table1.lookup(at_2048(plain))["mAP"].mean == 31.5
    # seg3dto2d.fusion.enabled=false feeds zeros: Table 5's row "without"
    table5 = [t for t in PAPER_TABLES if t.section == "table5_3d_to_2d_fusion"][0]
    assert table5.key(at_2048({**plain, "seg3dto2d": {"fusion": {"mode": "fuse", "enabled": False}}})) == ("without",)


def test_the_pipeline_facet_writes_each_cascade_as_the_paper_does():
    from mtc.report.paper import facets

    def pipeline(stages, painter=False, recursions=1):
        config = {"cascade": {"stages": stages, "painter": painter, "recursions": recursions}}
        return facets(config, ["pipeline"])[0]

    full = ["proposer", "seg3dto2d", "refiner"]
    assert pipeline(["proposer"]) == "3d" and pipeline(["painter"]) == "2d"
    assert pipeline(["proposer", "refiner"]) == "3d3d" and pipeline(full) == "3d2d3d"
    assert pipeline(["proposer"], painter=True) == "2d3d"  # PointPainting + VoteNet, not 2d3d2d3d
    assert pipeline(full, painter=True) == "2d3d2d3d"
    assert pipeline(full, painter=True, recursions=2) == "2d3d2d3d2d3d"  # (2D->3D) x 3: Table 1's 2d3d_x3
    assert pipeline(full, painter=True, recursions=3) == "2d3d2d3d2d3d2d3d"  # Table 6's last row
    assert pipeline(["proposer", "mystery"]) is None


def test_preset_labels_name_the_table_and_its_rows(tmp_path):
    # As conf/experiment/synthetic_table2 writes them: table.row = the training fusion, table.base the
    # base evaluation's test fusion, the variant "dl3+aux" the other test fusion.
    for number, (row, cascade) in enumerate([("none", CONFIG_3D3D), ("aux", CONFIG_3D2D3D)]):
        config = {**cascade, "table": {"name": "table2", "row": row, "base": "none" if row == "none" else "dl3"}}
        variants = {} if row == "none" else {"dl3+aux": (["refiner.fusion_test=dl3+aux"], detection_runs(0.3, 0.0))}
        write_job(tmp_path, number, [f"+experiment/rows/table2@_global_={row}", "seed=0"], config,
                  detection_runs(0.2, 0.0), variants=variants)
    report = make_report(tmp_path)
    assert report.paper.section == "table2_head_fusion"
    table = report_table(report.rows, report.paper)
    assert table.rows == ("none", "aux · dl3", "aux · dl3+aux")
    assert [row[table.columns.index("paper mAP")].mean for row in table.cells] == pytest.approx([0.2931, 0.30, 0.3109])
    # Synthetic Table 3 rows train fewer epochs than the paper's: the labels still match.
    config = {**CONFIG_3D3D, "trainer": {"max_epochs": 40}, "table": {"name": "table3", "row": "3d3d_240ep"}}
    assert [t for t in PAPER_TABLES if t.aliases[0] == "table3"][0].lookup(config)["mAP"].mean == 29.31


def test_a_table2_sweep_sets_the_papers_train_miou_beside_the_fused_heads_gap(tmp_path):
    """Table 2 publishes the training-split mIoU of the head the Refiner fuses in training (dl3 89.80,
    aux 65.37): the gap section gives it beside that head's row, and no other."""
    for number, row in enumerate(["dl3", "aux"]):
        config = {**CONFIG_3D2D3D, "refiner": {**CONFIG_3D2D3D["refiner"], "fusion_train": row, "fusion_test": "dl3"},
                  "table": {"name": "table2", "row": row, "base": "dl3"}}
        runs = [{**run, "seg3dto2d/dl3/mIoU": 0.40, "seg3dto2d/aux/mIoU": 0.30} for run in detection_runs(0.2, 0.0)]
        job = write_job(tmp_path, number, [f"+experiment/rows/table2@_global_={row}", "seed=0"], config, runs)
        write_train_split(job, {"seg3dto2d/dl3/mIoU": 0.70, "seg3dto2d/aux/mIoU": 0.50, "mAP": 0.5})
    report = make_report(tmp_path)
    assert report.paper.section == "table2_head_fusion"
    gaps = {(g["setting"], g["head"]): g["paper_train"]
            for g in json.loads((tmp_path / "report" / "report.json").read_text())["train_val_gaps"]}
    labels = {row: label for label, row in zip(report_table(report.rows, report.paper).rows, ["dl3", "aux"])}
    assert gaps == {(labels["dl3"], "dl3"): pytest.approx(0.898), (labels["dl3"], "aux"): None,
                    (labels["aux"], "dl3"): None, (labels["aux"], "aux"): pytest.approx(0.6537)}
    markdown = (tmp_path / "report" / "report.md").read_text()
    assert "| gap | paper train mIoU |" in markdown
    assert f"| {labels['aux']} | seg3dto2d | aux | 1 | 50.0 | train split (eval mode) | 30.0 | 20.0 | 65.37 |" in markdown
    assert f"| {labels['aux']} | seg3dto2d | dl3 | 1 | 70.0 | train split (eval mode) | 40.0 | 30.0 | - |" in markdown


def test_variant_rows_follow_the_configured_order(tmp_path):
    config = {**CONFIG_3D3D, "eval": {"variants": {"512": [], "4096": [], "1024": []}}}
    names = ["1024", "4096", "512", "extra_2", "extra_10"]
    write_job(tmp_path, 0, ["seed=0"], config, detection_runs(0.2, 0.0),
              variants={name: ([], detection_runs(0.2, 0.0)) for name in names})
    assert [row.variant for row in build_rows(load_sweep(tmp_path))] == [None, "512", "4096", "1024", "extra_2",
                                                                          "extra_10"]


def test_rows_follow_the_presets_listed_order_not_the_folder_names(tmp_path):
    """Job folders named after their row (3d2d3d_s0 sorts before 3d3d_s0) report in the order of the
    preset's hydra.sweeper.params; a job whose hydra.yaml is unreadable still reports."""
    rows_key = "+experiment/rows/benchmark@_global_"
    params = {"hydra": {"sweeper": {"params": {rows_key: "3d,3d3d,3d2d3d", "seed": "0,1"}}}}
    for name in ("3d", "3d2d3d", "3d3d"):
        for seed in (1, 0):
            job = write_job(tmp_path, 0, [f"{rows_key}={name}", f"seed={seed}"], CONFIG_3D3D,
                            detection_runs(0.2, 0.01 * seed))
            job = job.rename(tmp_path / f"{name}_s{seed}")
            (job / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump(params))
    (tmp_path / "3d_s1" / ".hydra" / "hydra.yaml").write_text("hydra: {sweeper: [")   # torn: no order from it
    sweep = load_sweep(tmp_path)
    assert [job.name for job in sweep.jobs][:2] == ["3d2d3d_s0", "3d2d3d_s1"]   # folders: natural order
    assert sweep.jobs[2].sweep_params == {rows_key.lstrip("+"): ("3d", "3d3d", "3d2d3d"), "seed": ("0", "1")}
    assert all(job.status == "completed" for job in sweep.jobs)
    rows = build_rows(sweep)
    assert [row.setting[rows_key.lstrip("+")] for row in rows] == ["3d", "3d3d", "3d2d3d"]
    assert rows[0].jobs == ("3d_s0", "3d_s1")
    # Without hydra.yaml files: the order of the first job of each setting, i.e. the folders' natural order.
    for job in sweep.jobs:
        (job.path / ".hydra" / "hydra.yaml").unlink()
    assert [row.setting[rows_key.lstrip("+")] for row in build_rows(load_sweep(tmp_path))] == ["3d2d3d", "3d3d", "3d"]


PRESETS = Path(__file__).resolve().parents[1] / "conf" / "experiment"


@pytest.mark.parametrize("preset", sorted(p.stem for p in PRESETS.glob("synthetic_table*.yaml")))
def test_every_synthetic_preset_row_finds_its_paper_row(tmp_path, preset):
    """Compose each row of each synthetic preset (its sweeper params) and each variant: every one but a
    base evaluation that is not a paper row (Table 4's "train") gets published numbers."""
    from omegaconf import OmegaConf
    from test_train_eval import compose_train

    from mtc.report.stats import apply_overrides

    params = yaml.safe_load((PRESETS / f"{preset}.yaml").read_text())["hydra"]["sweeper"]["params"]
    assert len(params) == 1, params
    (key, values), = params.items()
    tables = {table.aliases[0]: table for table in PAPER_TABLES}
    matched = 0
    for value in str(values).split(","):
        cfg = compose_train(tmp_path, [f"experiment={preset}", f"{key}={value}"])
        config = OmegaConf.to_container(cfg, resolve=True)
        config.pop("hydra", None)
        table = tables[config["table"]["name"]]
        evaluations = [(None, config)] + [(name, apply_overrides(config, overrides))
                                          for name, overrides in config["eval"]["variants"].items()]
        for variant, variant_config in evaluations:
            found = table.lookup(variant_config, variant)
            if found is None:
                assert (table.aliases[0], variant, config["table"]["base"]) == ("table4", None, "train")
            matched += found is not None
        assert choose_paper_table([(c, v) for v, c in evaluations]) is table
    assert matched >= 2


def test_a_2d_only_sweep_ranks_trainings_by_the_output_heads_miou(tmp_path):
    config = {"cascade": {"name": "2d", "stages": ["painter"]}, "painter": {"output_head": "aux",
                                                                            "network": {"backbone": {"depth": 50}}}}
    for seed, miou in enumerate([0.3, 0.5, 0.4]):
        runs = [{"painter/dl3/mIoU": 0.9 - miou, "painter/aux/mIoU": miou + 0.01 * e} for e in range(3)]
        write_job(tmp_path, seed, [f"seed={seed}"], config, runs)
    report = make_report(tmp_path)
    (row,) = report.rows
    assert row.headline == "painter/aux/mIoU" and row.best_job == "1"
    assert report.paper.section == "table8_first_2d_backbone"   # the 2D-only ResNet50 baseline: 50.22
    table = report_table(report.rows, report.paper)
    assert table.cells[0][table.columns.index("paper 2D mIoU")].mean == pytest.approx(0.5022)
    assert table.rows == ("all jobs",)


def test_training_curves_resume_versions_and_pngs(table1_sweep):
    job = table1_sweep / "0"
    for version, rows in ((0, [(0, 0, "1.0", "", ""), (0, 1, "3.0", "", ""), (0, 1, "", "2.0", ""),
                               (0, 1, "", "", "0.1"), (1, 3, "", "9.0", "")]),
                          (1, [(1, 3, "", "1.5", ""), (1, 3, "", "", "0.2")])):
        folder = job / "csv" / f"version_{version}"
        folder.mkdir(parents=True)
        with (folder / "metrics.csv").open("w", newline="") as stream:
            writer = csv.writer(stream)
            writer.writerow(["epoch", "step", "train/loss_step", "train/loss_epoch", "val/mAP"])
            writer.writerows(rows)
    curves = read_training_curves(job)
    # Epoch 1 of version 0 is replaced by the resumed version 1; step values are not plotted.
    assert curves == {"train/loss": {0: 2.0, 1: 1.5}, "val/mAP": {0: 0.1, 1: 0.2}}
    make_report(table1_sweep)
    for name in ("curves_train_loss.png", "curves_val_mAP.png"):
        image = cv2.imread(str(table1_sweep / "report" / name))
        assert image is not None and image.shape[0] > 100 and (image < 250).any()
    (job / "csv" / "version_1" / "metrics.csv").write_text("epoch,step,train/loss_epoch\nx,1,2\n")
    with pytest.raises(ValueError, match="version_1/metrics.csv"):
        read_training_curves(job)


def test_a_log_axis_draws_a_geometric_fall_as_a_straight_line_and_the_labels_keep_apart():
    from mtc.report.charts import SERIES_COLOURS, Series, _log_ticks, line_chart

    def line_rows(image, columns):  # the middle row of the first series' colour in each pixel column
        mask = (np.abs(image.astype(int) - SERIES_COLOURS[0]).sum(-1) < 60)
        return [np.flatnonzero(mask[:, column]).mean() for column in columns]

    fall = [Series("job 0", [0, 1, 2], [1000.0, 100.0, 10.0])]
    for log_y in (True, False):
        image = line_chart(fall, "", "epoch", "grad_norm", log_y=log_y)
        width = image.shape[1]
        left, right = 58, width - 12  # the plot's frame (line_chart's margins), the x range padded by 5 %
        columns = [round(left + (right - left) * (0.05 + 0.9 * t)) for t in (0.02, 0.5, 0.98)]
        first, middle, last = line_rows(image, columns)
        # On the log axis 100 lies halfway between 1000 and 10; on a linear one it lies near 10.
        assert (abs(middle - (first + last) / 2) < 3) == log_y, (log_y, first, middle, last)
    np.testing.assert_allclose(_log_ticks(0.9, 4.1), [1, 2, 3, 4])  # decades when the axis spans three or more
    np.testing.assert_allclose(10 ** _log_ticks(1.0, 2.0), [10, 20, 50, 100])  # 2s and 5s inside them
    assert len(_log_ticks(0.1, 0.2)) == 2  # inside one decade: its ends
    # Zero and negative values cannot be drawn on a log axis: skipped, not a crash or a NaN axis.
    assert (line_chart([Series("a", [0, 1, 2], [0.0, -1.0, 5.0])], "t", "x", "y", log_y=True) < 250).any()
    # The title and the y axis's name are on lines of their own, whatever their lengths.
    inked_rows = [set(np.flatnonzero((chart[:40] < 200).any(axis=(1, 2))))
                  for chart in (line_chart(fall, "a long title " * 5, "epoch", ""),
                                line_chart(fall, "", "epoch", "a_long_y_axis_name", log_y=True))]
    assert inked_rows[0] and inked_rows[1] and not inked_rows[0] & inked_rows[1]


def test_tick_labels_stay_apart_on_a_narrow_axis_and_zero_reads_0():
    from mtc.report.charts import _tick_labels, _ticks

    # Three trainings' mAP within 0.002 of each other: at 3 significant digits 0.1465 read 0.147.
    ticks = _ticks(0.1457, 0.1476)
    labels = _tick_labels(ticks)
    assert len(ticks) >= 3 and len(set(labels)) == len(labels), labels
    assert [float(label) for label in labels] == pytest.approx(list(ticks))
    assert _tick_labels(_ticks(0.0, 19.0, integer=True)) == ["0", "5", "10", "15"]  # no digits added where none are needed
    # The tick at zero of an axis across it is 0, not a float residue such as 5.55e-17 or -0.
    assert "0" in _tick_labels(_ticks(-0.31, 0.52)) and "0" in _tick_labels(_ticks(-0.3, 0.3, count=6))


def test_pr_curves_round_trip_and_are_drawn(tmp_path):
    unit = [0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]
    preds = [{"boxes": np.array([unit, [4.4, 0, 0.5, 1, 1, 1, 0]]), "scores": np.array([0.9, 0.8]),
              "labels": np.array([0, 0])}]
    gts = [{"boxes": np.array([unit, [4.0, 0, 0.5, 1, 1, 1, 0]]), "labels": np.array([0, 0])}]
    result = evaluate_detections(preds, gts, ("a", "b"), iou_thresholds=(0.25, 0.5, 0.75), return_curves=True)
    path = save_pr_curves(tmp_path / "pr_curves.npz", result.curves, ("a", "b"), seed=3)
    loaded = load_pr_curves(path)
    assert sorted(loaded) == [("0.25", "a"), ("0.50", "a")]   # only the plotted thresholds are kept
    np.testing.assert_allclose(loaded[("0.50", "a")].precision, [1.0, 0.5])
    np.testing.assert_allclose(loaded[("0.25", "a")].recall, [0.5, 1.0])
    png = draw_pr_curves(loaded, ("a", "b"), tmp_path / "pr_curves.png")
    image = cv2.imread(str(png))
    assert image is not None and (image < 250).any()
    (tmp_path / "bad.npz").write_bytes(b"nope")
    with pytest.raises(ValueError, match="bad.npz"):
        load_pr_curves(tmp_path / "bad.npz")
    assert isinstance(loaded[("0.25", "a")], PRCurve)


def test_the_engine_writes_pr_curves_next_to_the_tables(tmp_path):
    from mtc.engine.evaluate import EvaluatedResult
    from mtc.engine.report import write_evaluation_report

    curve = PRCurve(np.array([0.9, 0.5]), np.array([0.5, 1.0]), np.array([1.0, 1.0]))
    runs = summarize_runs([{"mAP": 0.5, "bathtub/AP@0.25": math.nan}, {"mAP": 0.7, "bathtub/AP@0.25": math.nan}])
    result = EvaluatedResult(seeds=runs.seeds, runs=runs.runs, mean=runs.mean, std=runs.std,
                             curves={("0.25", "bed"): curve, ("0.50", "bed"): curve}, class_names=("bed",),
                             curve_seed=0)
    write_evaluation_report(result, tmp_path, "test")
    # Strict JSON: a class without ground truth is null, not Python's bare NaN (which jq and browsers refuse).
    metrics = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=lambda name: pytest.fail(name))
    assert metrics["mean"]["mAP"] == pytest.approx(0.6) and metrics["mean"]["bathtub/AP@0.25"] is None
    from mtc.report.sweep import read_metrics

    assert math.isnan(read_metrics(tmp_path / "metrics.json").runs[1]["bathtub/AP@0.25"])  # read back as NaN
    assert ("0.50", "bed") in load_pr_curves(tmp_path / "pr_curves.npz")
    assert (tmp_path / "pr_curves.png").stat().st_size > 0


def test_bad_folders_and_the_cli(tmp_path, table1_sweep, capsys):
    from mtc.cli.report import main

    with pytest.raises(SweepError, match=str(tmp_path / "missing")):
        load_sweep(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "is not a multirun folder" in capsys.readouterr().err
    # A single run of a painted cascade: its painter/ run was taken for the sweep's one job.
    run = tmp_path / "runs" / "2026-12-25_02-57-29"
    write_job(run.parent, run.name, ["cascade=2d3d2d3d"])
    write_job(run, "painter", ["cascade=2d"])
    assert main([str(run)]) == 2
    assert f"{run} is a single run, not a multirun folder: its tables are in {run / 'evaluation'}" in \
        capsys.readouterr().err
    failed_only = tmp_path / "failed"
    write_job(failed_only, 0, ["seed=0"], status={"status": "failed", "error": "boom"})
    assert main([str(failed_only)]) == 2
    assert "boom" in capsys.readouterr().err
    out = tmp_path / "elsewhere"
    assert main([str(table1_sweep), "--out", str(out), "--ignore-key", "seed"]) == 0
    assert (out / "report.md").is_file() and "report written to" in capsys.readouterr().out
    (tmp_path / "afile").write_text("x")  # a traceback after the printed table before
    for target in (tmp_path / "afile", tmp_path / "afile" / "sub"):
        assert main([str(table1_sweep), "--out", str(target)]) == 2
        captured = capsys.readouterr()
        assert f"cannot write the report there: {tmp_path / 'afile'} is not a folder" in captured.err
        assert "Bathtub" not in captured.out
    with pytest.raises(SystemExit):
        main(["--help"])


@pytest.mark.slow
def test_a_real_multirun_is_reported(tmp_path):
    from test_train_eval import TINY

    overrides = [o for o in TINY if not o.startswith("logger=")] + ["logger=csv", "eval.pictures=0", "seed=0,1",
                                                                     f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    env = {**os.environ, "MTC_ROOT": str(tmp_path), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", *overrides], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    from mtc.cli.report import main

    assert main([str(tmp_path / "sweep")]) == 0
    data = json.loads((tmp_path / "sweep" / "report" / "report.json").read_text())
    (row,) = data["rows"]
    assert row["jobs"] == ["0", "1"] and row["all"]["evaluations"] == 4
    maps = [json.loads((tmp_path / "sweep" / job / "evaluation" / "metrics.json").read_text())["mean"]["mAP"]
            for job in ("0", "1")]
    assert row["best"]["mean"]["mAP"] == pytest.approx(max(maps))
    assert (tmp_path / "sweep" / "report" / "curves_train_loss.png").is_file()
    assert (tmp_path / "sweep" / "0" / "evaluation" / "pr_curves.npz").is_file()

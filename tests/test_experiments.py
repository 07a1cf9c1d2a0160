"""The paper-table presets (conf/experiment/), the protocol switch, eval.variants, job status files,
a sweep with a failing job, and the SLURM launcher config."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf, open_dict

from mtc.engine.build import ConfigError, compose_run
from mtc.engine.job_status import job_status, list_jobs, read_status
from mtc.engine.variants import check_variants

from test_train_eval import TINY  # the tiny sizes of the training tests (tests/ is on sys.path)

CONF = Path(__file__).resolve().parents[1] / "conf"
VARIANTS = ("paper", "synthetic")
TABLES = ("table1", "table2", "table3", "table4", "table5", "table6", "table8")
ROW_KEY = "+experiment/rows/{}@_global_"


def compose_job(tmp_path: Path, overrides: list[str]):
    """One job's configuration, with its interpolations resolvable (paths, hydra:)."""
    return compose_run(overrides, root_dir=tmp_path, output_dir=tmp_path / "run")


def jobs_of(tmp_path: Path, overrides: list[str]) -> list:
    """Every job of ``mtc-train -m *overrides``, composed."""
    return [compose_job(tmp_path, job) for job in list_jobs(overrides)]


# Tables whose paper rows differ from the synthetic ones (schedules, points); the others share their
# rows (conf/experiment/rows/, a swept key), so a paper preset composes only its first job here.
PAPER_OWN_ROWS = ("table3", "table4")


@pytest.fixture(scope="module")
def job_lists() -> dict[tuple[str, str], list[list[str]]]:
    """(variant, table) -> the override lists of ``mtc-train -m experiment=<variant>_<table>``'s jobs."""
    return {(v, t): list_jobs([f"experiment={v}_{t}"]) for v in VARIANTS for t in TABLES}


@pytest.fixture(scope="module")
def presets(tmp_path_factory, job_lists) -> dict[tuple[str, str], list]:
    """(variant, table) -> the composed jobs (Hydra takes ~0.3-0.8 s a composition, hence not all paper ones)."""
    tmp_path = tmp_path_factory.mktemp("presets")
    return {(v, t): [compose_job(tmp_path, job) for job in
                     (jobs if v == "synthetic" or t in PAPER_OWN_ROWS else jobs[:1])]
            for (v, t), jobs in job_lists.items()}


def test_paper_presets_sweep_the_same_rows_as_the_synthetic_ones(job_lists):
    for table in TABLES:
        paper, synthetic = job_lists["paper", table], job_lists["synthetic", table]
        assert [job[:-1] for job in paper] == [[o.replace("table3_synthetic", "table3_paper") for o in job[:-1]]
                                                for job in synthetic], table
        assert {job[-1] for job in paper} == {f"experiment=paper_{table}"}


def by_row(jobs) -> dict[str, object]:
    rows = {job.table.row: job for job in jobs}
    assert len(rows) == len(jobs), f"two jobs claim the same row: {[j.table.row for j in jobs]}"
    return rows


# The presets that are not a paper table's: the benchmark, the claims of issue 6 and the single real-data
# runs (docs/sunrgbd.md).
OTHER_PRESETS = ("synthetic_benchmark", "synthetic_claims", "sunrgbd_")


def test_every_table_has_both_presets_and_nothing_else():
    names = {p.stem for p in CONF.glob("experiment/*.yaml")}
    tables = {name for name in names if not name.startswith(OTHER_PRESETS)}
    assert tables == {f"{v}_{t}" for v in VARIANTS for t in TABLES}
    assert (CONF / "experiment" / "README.md").is_file()


def test_the_synthetic_benchmark_trains_every_cascade_over_three_seeds(tmp_path):
    jobs = jobs_of(tmp_path, ["experiment=synthetic_benchmark"])
    assert sorted((job.cascade.name, job.seed) for job in jobs) == sorted(
        (cascade, seed) for cascade in ("3d", "3d3d", "3d2d3d", "2d3d2d3d") for seed in (0, 1, 2))
    assert {job.table.row for job in jobs} == {"3d", "3d3d", "3d2d3d", "2d3d2d3d"}
    for job in jobs:
        assert job.data.synthesize.train == 1000 and job.data.synthesize.val == 250
        assert "synthetic_benchmark" in job.data.root  # its own rooms, not the main job's 200 + 50
        assert job.recipe.name == "synthetic_small" and job.proposer.network.proposal_head.num_proposals == 64
        assert job.eval.train_split
        variants = dict(job.eval.variants)
        assert variants == ({"2d3d_x3": ["cascade.recursions=2", "cascade.name=2d3d_x3"]}
                            if job.cascade.name == "2d3d2d3d" else {})


def test_the_cpu_benchmark_is_the_same_sweep_at_a_cpu_size(tmp_path):
    jobs = jobs_of(tmp_path, ["experiment=synthetic_benchmark_cpu"])
    assert sorted((job.cascade.name, job.seed) for job in jobs) == sorted(
        (cascade, seed) for cascade in ("3d", "3d3d", "3d2d3d", "2d3d2d3d") for seed in (0, 1, 2))
    for job in jobs:
        assert "synthetic_benchmark_cpu" in job.data.root
        assert (job.data.synthesize.train, job.data.synthesize.val) == (400, 200)
        assert job.trainer.max_epochs == 6 and list(job.recipe.scheduler.milestones) == [4, 5]
        assert job.data.eval_short_side == 96
        for stage in ("painter", "seg3dto2d"):  # the main job's 2D networks, not the paper's output stride 8
            assert job[stage].network.backbone.output_stride == 16
    assert {job.cascade.name: dict(job.eval.variants) for job in jobs}["2d3d2d3d"] == {
        "2d3d_x3": ["cascade.recursions=2", "cascade.name=2d3d_x3"]}


def test_the_long_cpu_benchmark_is_the_cpu_benchmark_at_1000_steps(tmp_path):
    short = {(job.cascade.name, job.seed): job for job in jobs_of(tmp_path, ["experiment=synthetic_benchmark_cpu"])}
    long = {(job.cascade.name, job.seed): job for job in jobs_of(tmp_path, ["experiment=synthetic_benchmark_cpu_long"])}
    assert sorted(long) == sorted(short)
    for key, job in long.items():
        assert job.trainer.max_epochs == 20 and list(job.recipe.scheduler.milestones) == [13, 17]
        assert job.trainer.check_val_every_n_epoch == 20
        assert 20 * job.data.synthesize.train // job.data.batch_size == 1000   # steps per stage
        # Everything else is the 300-step benchmark's: its rooms, networks, evaluation and variants.
        for section in ("data", "painter", "proposer", "seg3dto2d", "refiner", "eval", "cascade"):
            assert job[section] == short[key][section], section


def test_the_claims_preset_is_the_40_epoch_recipe_over_three_training_seeds(tmp_path):
    """Issue 6's and 8's proof: 3d, 3d3d, 3d2d3d and 2d3d2d3d at docs/results.md's recipe (the default
    rooms, 1000 steps), each training evaluated 5 times."""
    jobs = jobs_of(tmp_path, ["experiment=synthetic_claims"])
    assert [(job.cascade.name, job.seed) for job in jobs] == [
        (cascade, seed) for cascade in ("3d", "3d3d", "3d2d3d", "2d3d2d3d") for seed in (0, 1, 2)]
    assert {job.cascade.name: dict(job.eval.variants) for job in jobs}["2d3d2d3d"] == {
        "2d3d_x3": ["cascade.recursions=2", "cascade.name=2d3d_x3"]}
    for job in jobs:
        assert job.recipe.name == "synthetic_small" and job.trainer.max_epochs == 40
        assert (job.data.synthesize.train, job.data.synthesize.val) == (200, 50)
        assert job.data.root.endswith("data/synthetic/sunrgbd_trainval")   # the main job's rooms
        assert job.table.name == "table1" and job.table.row == job.cascade.name
        assert job.seg3dto2d.network.backbone.output_stride == 16   # the small preset's 2D network
        assert list(job.eval.seeds) == [0, 1, 2, 3, 4]   # the paper's 5 evaluations
        assert job.eval.train_split   # Table 2's gap on the training scenes, in eval mode


@pytest.mark.parametrize("variant", VARIANTS)
def test_presets_set_their_variants_settings(presets, variant):
    for table in TABLES:
        for job in presets[variant, table]:
            assert job.table.name == table
            check_variants(job)  # every variant's override applies to the job's configuration
            if variant == "paper":
                assert job.data._target_.endswith("SUNRGBDDataModule")
                assert job.recipe.name == "paper" and job.trainer.accelerator == "gpu"
                assert job.proposer.network.backbone.num_points[0] == 2048
                assert job.refiner.network.point_mlp == [128, 128, 1024] and job.refiner.points_per_roi == 512
                for stage in ("painter", "seg3dto2d"):   # §4.0: ImageNet-pretrained ResNets
                    assert job[stage].network.backbone.pretrained == "imagenet", (table, stage)
            else:
                assert job.data._target_.endswith("SyntheticDataModule")
                assert job.recipe.name == "synthetic_small" and job.trainer.accelerator == "cpu"
                assert job.proposer.network.backbone.num_points[0] == 512
                assert job.refiner.points_per_roi == 128
                assert job.seg3dto2d.network.backbone.pretrained is None   # nothing is downloaded on a CPU preset


def test_table1_trains_three_cascades_and_evaluates_2d3d_x3_as_a_variant(presets, variant="synthetic"):
    rows = by_row(presets[variant, "table1"])
    assert {r: j.cascade.name for r, j in rows.items()} == {"3d3d": "3d3d", "3d2d3d": "3d2d3d", "2d3d2d3d": "2d3d2d3d"}
    assert dict(rows["2d3d2d3d"].eval.variants) == {"2d3d_x3": ["cascade.recursions=2", "cascade.name=2d3d_x3"]}
    assert not rows["3d3d"].eval.variants and not rows["3d2d3d"].eval.variants


def test_table2_rows_are_the_papers_train_and_test_fusions(presets, variant="synthetic"):
    evaluated = set()
    for row, job in by_row(presets[variant, "table2"]).items():
        fused = job.refiner.segmentation_stage is not None
        assert job.cascade.name == ("3d2d3d" if fused else "3d3d")
        train = job.refiner.fusion_train if fused else "none"
        assert row == train
        tests = [job.table.base] + [o.split("=")[1] for v in job.eval.variants.values() for o in v]
        assert job.table.base == (job.refiner.fusion_test if fused else "none")
        assert job.eval.train_split   # the train mIoU column: the training scenes, evaluated
        # Row 2 fuses the DL3 features "without 2D supervision"; rows 3-6 "add 2D supervision".
        assert job.seg3dto2d.loss.weight == (0.0 if train == "dl3_features" else 1.0)
        evaluated |= {(train, test) for test in tests}
    assert evaluated == {(r["train"], r["test"]) for r in paper_rows("table2_head_fusion")}


@pytest.mark.parametrize("variant, short, long", [("paper", 180, 240), ("synthetic", 30, 40)])
def test_table3_schedules(presets, variant, short, long):
    rows = by_row(presets[variant, "table3"])
    assert set(rows) == set(paper_rows("table3_3d_baseline"))
    assert [rows[r].cascade.name for r in ("votenet_180ep", "votenet_240ep", "3d3d_240ep")] == ["3d", "3d", "3d3d"]
    assert [rows[r].trainer.max_epochs for r in ("votenet_180ep", "votenet_240ep", "3d3d_240ep")] == [short, long, long]
    for job in rows.values():  # the learning-rate steps at the recipe's fractions of training
        fractions = [m / job.trainer.max_epochs for m in job.recipe.scheduler.milestones]
        assert fractions == pytest.approx([160 / 240, 210 / 240], abs=0.02)


@pytest.mark.parametrize("variant, base, points", [("paper", "512", [1024, 2048, 4096]),
                                                   ("synthetic", "train", [512, 1024, 2048, 4096])])
def test_table4_evaluates_points_per_roi_without_retraining(presets, variant, base, points):
    rows = by_row(presets[variant, "table4"])
    assert set(rows) == set(paper_rows("table4_points_per_roi")) == {"3d3d", "3d2d3d"}
    for job in rows.values():
        assert job.table.base == base
        assert {name: list(o) for name, o in job.eval.variants.items()} == {
            str(n): [f"refiner.eval_points_per_roi={n}", f"seg3dto2d.fusion.eval_points_per_proposal={n}"] for n in points}
    if variant == "paper":
        assert rows["3d2d3d"].refiner.eval_points_per_roi == 512 == rows["3d2d3d"].seg3dto2d.fusion.points_per_proposal
        assert rows["3d2d3d"].seg3dto2d.fusion.eval_points_per_proposal is None  # the training's 512


# The paper's tables whose rows repeat Table 4's 2048-point figures (Table 5's "with", Table 6's and
# Table 8's 3D->2D->3D row: 51.03 / 31.46; Table 1's means), and the single real-data runs of Table 1.
EVALUATED_WITH_2048 = ("table1", "table5", "table6", "table8")


@pytest.mark.parametrize("table", TABLES)
def test_paper_presets_evaluate_with_the_points_their_paper_rows_were_measured_with(presets, table):
    for job in presets["paper", table]:
        evaluation = 2048 if table in EVALUATED_WITH_2048 else 512
        assert job.refiner.points_per_roi == 512 == job.seg3dto2d.fusion.points_per_proposal  # training
        assert job.refiner.eval_points_per_roi == evaluation, table
        assert (job.seg3dto2d.fusion.eval_points_per_proposal or 512) == evaluation, table


@pytest.mark.parametrize("table", TABLES)
def test_paper_presets_label_refined_boxes_as_the_paper_and_synthetic_ones_with_both_heads(presets, table):
    # The paper's Refiner predicts the box's class type (§3.4); the product of both heads' was chosen on
    # the synthetic rooms (docs/results.md) and is not measured on SUN RGB-D.
    assert {job.refiner.class_source for job in presets["paper", table]} == {"refiner"}, table
    assert {job.refiner.class_source for job in presets["synthetic", table]} == {"product"}, table


def test_which_heads_label_the_main_job_the_benchmarks_and_a_real_data_run(tmp_path):
    for overrides in ([], ["experiment=synthetic_benchmark"], ["experiment=synthetic_benchmark_cpu_long"]):
        assert compose_job(tmp_path, overrides).refiner.class_source == "product", overrides
    assert compose_job(tmp_path, ["experiment=sunrgbd_paper_2d3d2d3d"]).refiner.class_source == "refiner"


@pytest.mark.parametrize("cascade", ["3d3d", "3d2d3d", "2d3d2d3d"])
def test_the_single_real_data_runs_of_table1_evaluate_with_2048_points(tmp_path, cascade):
    job = compose_job(tmp_path, [f"experiment=sunrgbd_paper_{cascade}"])
    assert job.refiner.points_per_roi == 512 and job.refiner.eval_points_per_roi == 2048
    assert job.seg3dto2d.fusion.points_per_proposal == 512 and job.seg3dto2d.fusion.eval_points_per_proposal == 2048


def test_table5_fusion_on_and_off(presets, variant="synthetic"):
    rows = by_row(presets[variant, "table5"])
    assert set(rows) == {"fuse", "drop"}
    assert all(job.cascade.name == "3d2d3d" and job.seg3dto2d.fusion.mode == row for row, job in rows.items())


def test_table6_recursions_are_variants_of_one_training(presets, variant="synthetic"):
    rows = by_row(presets[variant, "table6"])
    assert {r: j.cascade.name for r, j in rows.items()} == {"3d2d3d": "3d2d3d", "2d3d2d3d": "2d3d2d3d"}
    variants = {name: list(o) for name, o in rows["2d3d2d3d"].eval.variants.items()}
    assert variants == {"2d3d2d3d2d3d": ["cascade.recursions=2"], "2d3d2d3d2d3d2d3d": ["cascade.recursions=3"]}
    assert {"2d3d2d3d", *variants} | {"3d2d3d"} == set(paper_rows("table6_recursion"))


def test_table8_first_2d_backbones(presets, variant="synthetic"):
    rows = by_row(presets[variant, "table8"])
    assert set(rows) == set(paper_rows("table8_first_2d_backbone"))
    for row, job in rows.items():
        assert job.cascade.name == "2d3d2d3d" and job.cascade.painter
        assert f"resnet{job.painter.network.backbone.depth}" == row
        assert dict(job.eval.variants) == {"recursions_2": ["cascade.recursions=2"],
                                           "recursions_3": ["cascade.recursions=3"]}


def paper_rows(key: str):
    reference = Path(__file__).resolve().parents[2] / "shared" / "reference" / "paper_results.yaml"
    if not reference.is_file():
        raise FileNotFoundError(f"{reference} is missing: tests need ../shared beside the checkout")
    return OmegaConf.to_container(OmegaConf.load(reference))[key]


def test_protocol_paper_is_five_trainings_of_five_evaluations(tmp_path):
    quick = list_jobs(["experiment=synthetic_table1"])
    assert len(quick) == 3 and not any(o.startswith("seed=") for job in quick for o in job)
    assert list(compose_job(tmp_path, quick[0]).eval.seeds) == [0, 1, 2]
    paper = list_jobs(["experiment=synthetic_table1", "protocol=paper"])
    assert len(paper) == 15  # 3 trainings (2d3d_x3 is a variant) x 5 seeds
    pairs = {(next(o for o in job if o.startswith("seed=")), next(o for o in job if o.startswith("+experiment")))
             for job in paper}
    assert pairs == {(f"seed={s}", f"{ROW_KEY.format('table1')}={r}") for s in range(5)
                     for r in ("3d3d", "3d2d3d", "2d3d2d3d")}
    job = compose_job(tmp_path, paper[-1])
    assert list(job.eval.seeds) == [0, 1, 2, 3, 4] and job.seed == 4 and job.table.row == "2d3d2d3d"


def test_command_line_sweeps_compose_with_the_presets_params():
    # a new key multiplies the rows; a key the config sweeps is replaced by the command line's values
    assert len(list_jobs(["experiment=synthetic_table4", "seed=0,1"])) == 4
    assert len(list_jobs(["experiment=synthetic_table4", "protocol=paper", "seed=3"])) == 2
    assert [j[0] for j in list_jobs(["experiment=synthetic_table4", "cascade=3d3d"])] == ["cascade=3d3d"]
    assert len(list_jobs(["cascade=3d,3d3d", "seed=0,1,2"])) == 6  # no preset: the command line alone


def test_sunrgbd_paper_3d_keeps_its_five_evaluations(tmp_path):
    cfg = compose_job(tmp_path, ["experiment=sunrgbd_paper_3d"])
    assert list(cfg.eval.seeds) == [0, 1, 2, 3, 4] and cfg.proposer.network.backbone.num_points[0] == 2048


def test_bad_variants_are_refused_before_training(tmp_path):
    cfg = compose_job(tmp_path, ["+eval.variants.typo=['refiner.eval_points_per_rio=64']"])
    with pytest.raises(ConfigError, match=r"eval.variants.typo: .*eval_points_per_rio"):
        check_variants(cfg)
    with open_dict(cfg):
        cfg.eval.variants = {"a/b": ["refiner.eval_points_per_roi=64"]}
    with pytest.raises(ConfigError, match="'a/b' is not a usable folder name"):
        check_variants(cfg)
    # The trained weights must fit the variant's network: this one failed only after the training.
    with open_dict(cfg):
        cfg.eval.variants = {"narrow": ["refiner.network.fc=[64,64]"], "drop": ["seg3dto2d.fusion.mode=drop"],
                             "points": ["refiner.eval_points_per_roi=64"]}
    with pytest.raises(ConfigError, match=r"eval.variants.narrow: \['refiner.network.fc=\[64,64\]'\] change the "
                                          r"network's shape \(stages.refiner.*\), which only a retraining can"):
        check_variants(cfg)
    with open_dict(cfg):
        del cfg.eval.variants["narrow"]
    with pytest.raises(ConfigError, match=r"eval.variants.drop: .* change the network's shape \(stages.seg3dto2d"):
        check_variants(cfg)
    with open_dict(cfg):
        del cfg.eval.variants["drop"]
    assert check_variants(cfg) == {"points": ["refiner.eval_points_per_roi=64"]}
    with open_dict(cfg):  # a value the stage refuses names the variant, not the run's own key
        cfg.eval.variants = {"none": ["refiner.eval_points_per_roi=0"]}
    with pytest.raises(ConfigError, match=r"^eval.variants.none: refiner: Refiner: eval_points_per_roi must be"):
        check_variants(cfg)


def test_job_status_records_success_and_failure(tmp_path):
    with job_status(tmp_path / "ok") as record:
        assert read_status(tmp_path / "ok")["status"] == "running"
        record["headline"] = {"mAP": 0.5}
    done = read_status(tmp_path / "ok")
    assert done["status"] == "completed" and done["headline"] == {"mAP": 0.5} and done["seconds"] >= 0
    machine = {"cpu": "AMD EPYC", "cpus": 2}
    with pytest.raises(MemoryError, match="out of memory"):
        with job_status(tmp_path / "oom", machine=machine):
            assert read_status(tmp_path / "oom")["machine"] == machine  # known from the start
            raise MemoryError("out of memory")
    failed = read_status(tmp_path / "oom")
    assert failed["status"] == "failed" and failed["error"] == "MemoryError: out of memory"
    assert failed["machine"] == machine
    assert "raise MemoryError" in failed["traceback"]
    # A run refused by its checks (or interrupted) before it began leaves an earlier run's status as
    # it was; one that had begun, another error, or a folder of its own records the failure.
    completed = (tmp_path / "ok" / "status.json").read_text()
    for began, error, expected in ((False, ValueError, "completed"), (False, KeyboardInterrupt, "completed"),
                                   (True, ValueError, "failed"), (False, RuntimeError, "failed")):
        (tmp_path / "ok" / "status.json").write_text(completed)
        with pytest.raises(error, match="refused"):
            with job_status(tmp_path / "ok", refusals=(ValueError,)) as record:
                if began:
                    record.began()
                raise error("refused")
        assert read_status(tmp_path / "ok")["status"] == expected, (began, error)
        if expected == "completed":
            assert (tmp_path / "ok" / "status.json").read_text() == completed
    with pytest.raises(ValueError, match="refused"):
        with job_status(tmp_path / "new", refusals=(ValueError,)):
            raise ValueError("refused")
    assert read_status(tmp_path / "new")["error"] == "ValueError: refused"
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "status.json").write_text("{trunc")
    with pytest.raises(ValueError, match=r"bad/status.json: not valid JSON"):
        read_status(tmp_path / "bad")
    with pytest.raises(FileNotFoundError, match="no status file"):
        read_status(tmp_path / "nowhere")


def test_slurm_launcher_composes_with_overridable_keys():
    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        slurm = compose("train", overrides=["hydra/launcher=slurm", "hydra.launcher.partition=gpu"],
                        return_hydra_config=True)
        # The GPUs are said once, to Lightning: the job asks SLURM for as many, and a task per GPU.
        ddp = compose("train", overrides=["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4",
                                          "trainer.num_nodes=2"], return_hydra_config=True)
        local = compose("train", overrides=["hydra/launcher=submitit_local"], return_hydra_config=True)
    launcher = slurm.hydra.launcher
    assert launcher._target_ == "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
    assert launcher.partition == "gpu" and launcher.gpus_per_node == 1 and launcher.tasks_per_node == 1
    assert launcher.timeout_min > 0 and launcher.nodes == 1
    assert (ddp.hydra.launcher.nodes, ddp.hydra.launcher.gpus_per_node, ddp.hydra.launcher.tasks_per_node) == (2, 4, 4)
    assert local.hydra.launcher._target_.endswith("submitit_launcher.LocalLauncher")


# --- real runs -------------------------------------------------------------------------------------

TINY_3D3D = [o for o in TINY if not o.startswith("cascade=")] + [
    "cascade=3d3d", "eval.seeds=[0]", "eval.pictures=0", "trainer.max_epochs=1",
    "+eval.variants.same=['refiner.eval_points_per_roi=128']",
    "+eval.variants.points_32=['refiner.eval_points_per_roi=32']"]


@pytest.fixture(scope="module")
def variant_run(tmp_path_factory):
    from mtc.engine.train import train

    tmp_path = tmp_path_factory.mktemp("variants")
    cfg = compose_job(tmp_path, TINY_3D3D)
    with open_dict(cfg):
        cfg.paths.output_dir = str(tmp_path / "run")
    return tmp_path / "run", train(cfg)


def test_variants_write_their_reports_on_the_same_weights(variant_run):
    run, returned = variant_run
    base = json.loads((run / "evaluation" / "metrics.json").read_text())
    variants = run / "evaluation" / "variants"
    assert sorted(p.name for p in variants.iterdir()) == ["points_32", "same"]
    assert json.loads((variants / "points_32" / "overrides.json").read_text()) == ["refiner.eval_points_per_roi=32"]
    same = json.loads((variants / "same" / "metrics.json").read_text())
    assert same["runs"] == base["runs"]  # the rebuilt model with the training's own settings: identical figures
    assert (variants / "points_32" / "table.md").is_file()
    status = read_status(run)
    assert status["status"] == "completed" and status["headline"]["mAP"] == pytest.approx(returned)
    assert set(status["headline"]["variants"]) == {"same", "points_32"}


def test_a_variant_changes_what_the_refiner_sees(variant_run):
    from mtc.engine.build import build_datamodule
    from mtc.engine.checkpoint import load_model
    from mtc.engine.variants import rebuild_with_overrides
    from mtc.models.refiner import REFINED_BOXES, REFINED_CONFIDENCE

    run, _ = variant_run
    model, cfg = load_model(run / "checkpoints" / "last.ckpt")
    variant, variant_cfg = rebuild_with_overrides(model, ["refiner.eval_points_per_roi=32"])
    assert model.stages["refiner"].eval_points_per_roi == 128 and variant.stages["refiner"].eval_points_per_roi == 32
    assert variant_cfg.refiner.eval_points_per_roi == 32 and not variant.training
    for key, value in model.state_dict().items():
        assert torch.equal(variant.state_dict()[key], value)
    datamodule = build_datamodule(cfg)
    datamodule.setup("validate")
    batch = next(iter(datamodule.val_dataloader()))
    with torch.no_grad():
        before, after = model(dict(batch)), variant(dict(batch))
    assert not torch.equal(before[REFINED_CONFIDENCE], after[REFINED_CONFIDENCE])
    assert not torch.equal(before[REFINED_BOXES], after[REFINED_BOXES])
    with pytest.raises(ConfigError, match="change the network's shape"):
        rebuild_with_overrides(model, ["refiner.network.fc=[64,64]"])


def test_a_failing_job_does_not_stop_the_sweep(tmp_path):
    """Three jobs; the middle one names a missing Proposer checkpoint, which fails inside train().
    The sweep folder is the default one under the run root, which a multirun could not resolve
    until 2026-12-24 (paths.root_dir needed Hydra's runtime before Hydra had set it)."""
    overrides = [o for o in TINY if not o.startswith(("eval.seeds", "trainer.max_epochs"))] + [
        "eval.seeds=[0]", "eval.pictures=0", "trainer.max_epochs=1", "proposer.ckpt=null,missing.ckpt,null"]
    env = dict(os.environ, HYDRA_FULL_ERROR="0", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("MTC_ROOT", None)  # the root is the folder mtc-train starts in
    result = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", *overrides], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode != 0
    assert "Error executing job with overrides" in result.stderr and "missing.ckpt" in result.stderr
    [sweep] = (tmp_path / "outputs" / "train" / "multiruns").iterdir()
    for job in ("0", "2"):
        assert json.loads((sweep / job / "evaluation" / "metrics.json").read_text())["seeds"] == [0]
        assert read_status(sweep / job)["status"] == "completed"
    failed = read_status(sweep / "1")
    assert failed["status"] == "failed"
    assert failed["error"].startswith("CheckpointError: proposer.ckpt=/") and failed["error"].endswith(
        "/missing.ckpt: checkpoint file does not exist")   # stored absolute
    assert not (sweep / "1" / "evaluation").exists()
    launched = [OmegaConf.to_container(OmegaConf.load(sweep / str(n) / ".hydra" / "overrides.yaml")) for n in range(3)]
    assert launched == list_jobs(overrides)  # the listing is what Hydra's sweeper really runs
    failures = json.loads((sweep / "failures.json").read_text())
    assert [(f["job"], f["overrides"][-1]) for f in failures] == [(1, "proposer.ckpt=missing.ckpt")]
    assert "job #1" in result.stdout + result.stderr
    # The sweep ends with one line naming the job, not with its chained traceback (the job's status.json has it).
    assert "Traceback" not in result.stderr and "Traceback (most recent call last)" in failed["traceback"]
    assert (f"mtc-train: the sweep's job #1 failed: {failed['error']} (its traceback: {sweep}/1/status.json); "
            f"every failed job is listed in {sweep}/failures.json\n") in result.stderr


def test_a_sweep_runs_through_the_submitit_launcher(tmp_path):
    """hydra-submitit-launcher's local launcher, the SLURM one's machinery without SLURM. Its
    ``submitit_folder`` lies under the run root, which used to resolve Hydra's runtime before Hydra
    had set it: no submitit sweep could start."""
    overrides = [o for o in TINY if not o.startswith(("eval.seeds", "trainer.max_epochs"))] + [
        "hydra/launcher=submitit_local", "trainer.max_steps=1", "evaluate=false", "seed=0,1"]
    env = dict(os.environ, HYDRA_FULL_ERROR="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MTC_ROOT=str(tmp_path))
    result = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", *overrides], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    [sweep] = (tmp_path / "outputs" / "train" / "multiruns").iterdir()
    assert [read_status(sweep / job)["status"] for job in ("0", "1")] == ["completed", "completed"]
    assert (sweep / "0" / "checkpoints" / "last.ckpt").is_file()
    assert any((sweep / ".submitit").rglob("*_result.pkl"))  # the jobs ran as submitit jobs


ASKS_FOR_ONE = "but with hydra/launcher=slurm every job asks for trainer.num_nodes=1 trainer.devices=1"


@pytest.mark.parametrize("sweep, problem", [
    (["trainer.devices=1,2"], f"job 1 of the sweep (trainer.devices=2) runs on trainer.num_nodes=1 trainer.devices=2, {ASKS_FOR_ONE}"),
    (["trainer.num_nodes=range(1,3)"], "job 1 of the sweep (trainer.num_nodes=2) runs on trainer.num_nodes=2 trainer.devices=1"),
    (["trainer=default,ddp"], "job 1 of the sweep (trainer=ddp) runs on trainer.num_nodes=1 trainer.devices=2"),
    (["trainer.devices=shuffle(1,2)"], "a job of the sweep (trainer.devices=2) runs on"),  # Hydra numbers them anew
    # presets of the user's own that set the device count, found through hydra.searchpath
    (["experiment=one_gpu,four_gpus", "seed=0,1"],
     f"job 2 of the sweep (experiment=four_gpus seed=0) runs on trainer.num_nodes=1 trainer.devices=4, {ASKS_FOR_ONE}"),
    (["trainer=glob(d*)"], "job 0 of the sweep (trainer=ddp) runs on trainer.num_nodes=1 trainer.devices=2"),
    (["experiment=one_gpu,env_gpus"], "job 1 of the sweep (experiment=env_gpus): its trainer.num_nodes / trainer.devices "
                                      "do not resolve"),
])
def test_a_slurm_sweep_over_the_gpu_count_is_refused_before_submitting(tmp_path, sweep, problem):
    """Hydra resolves the launcher once, without the sweep: every job would ask SLURM for the same GPUs."""
    presets = tmp_path / "my_conf" / "experiment"
    presets.mkdir(parents=True)
    for name, devices in (("one_gpu", 1), ("four_gpus", 4), ("env_gpus", "${oc.env:MTC_TEST_UNSET_GPUS}")):
        (presets / f"{name}.yaml").write_text(f"# @package _global_\ntrainer:\n  devices: {devices}\n")
    env = dict(os.environ, MTC_ROOT=str(tmp_path))
    env.pop("MTC_TEST_UNSET_GPUS", None)
    result = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", "hydra/launcher=slurm",
                             f"hydra.searchpath=[file://{tmp_path / 'my_conf'}]", *sweep],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-3000:]
    assert f"mtc-train: error: {problem}" in result.stderr, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "outputs").exists()  # nothing submitted, no sweep folder


def test_jobs_that_differ_in_plain_values_are_composed_once(monkeypatch):
    from omegaconf import OmegaConf

    from mtc.engine.sweep_checks import value_keys

    swept = ["seed", "experiment", "trainer.devices", "trainer", "recipe.optimizer.lr", "painter/backbone", "cascade"]
    config = OmegaConf.create({"seed": 0, "trainer": {"devices": 1, "num_nodes": 1}})
    assert value_keys(config, swept, {"experiment", "cascade", "trainer"}) == {"seed", "recipe.optimizer.lr"}
    # a count that interpolates may follow any value: every job is composed
    config = OmegaConf.create({"seed": 0, "gpus": 2, "trainer": {"devices": "${gpus}", "num_nodes": 1}})
    assert value_keys(config, swept, {"experiment"}) == set()


def test_a_slurm_sweep_job_that_does_not_compose_is_refused_once_by_hydra(tmp_path):
    env = dict(os.environ, MTC_ROOT=str(tmp_path))
    result = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", "hydra/launcher=slurm",
                             "experiment=synthetic_table1,no_such_preset"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 1
    assert result.stderr.count("Could not find 'experiment/no_such_preset'") == 1, result.stderr[-3000:]
    assert "ResourceSweeps" not in result.stderr  # the check stands aside instead of adding a warning


def test_a_job_whose_settings_a_run_refuses_stops_the_sweep_before_any_job_runs(tmp_path):
    """data.num_points=-5 in job 1 failed when its turn came, after job 0 had trained."""
    env = dict(os.environ, MTC_ROOT=str(tmp_path))
    result = subprocess.run([sys.executable, "-m", "mtc.cli.train", "-m", *TINY, "cascade=3d",
                             "data.num_points=1024,-5", "seed=0,1"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 2, result.stderr[-3000:]
    assert result.stderr.endswith("mtc-train: error: job 2 of the sweep (data.num_points=-5 seed=0): "
                                  "data: num_points must be an integer >= 1, got -5\n"), result.stderr[-3000:]
    assert not (tmp_path / "outputs").exists() and not (tmp_path / "data").exists()  # nothing ran


def test_the_preflight_checks_each_setting_once_and_reads_no_file(tmp_path, monkeypatch):
    """Jobs that differ only in their seed are checked once, each as its launcher will run it (its
    ${hydra:...} settings resolved); a job's checkpoint is not read (an earlier job may write it); a
    painted cascade's Painter run is checked too; a job that does not compose is left to Hydra's sweeper;
    jobs submitted elsewhere are not judged by this machine's open3d."""
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig

    import mtc.engine.preflight
    from mtc.engine.sweep_checks import job_settings_problem

    checked = []
    check_settings = mtc.engine.preflight.check_settings

    def recorded(cfg, on_this_machine=True):
        checked.append((cfg.seed, cfg.proposer.ckpt, cfg.table.row, on_this_machine))
        check_settings(cfg, on_this_machine)

    monkeypatch.setattr(mtc.engine.preflight, "check_settings", recorded)
    monkeypatch.setenv("MTC_ROOT", str(tmp_path))
    missing = str(tmp_path / "written_by_an_earlier_job.ckpt")
    jobs = [["cascade=3d", f"seed={seed}", f"proposer.ckpt={ckpt}", "+table.row=${hydra:job.num}"]
            for ckpt in (missing, "null") for seed in (0, 1)]
    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        config = compose("train", overrides=["cascade=3d"], return_hydra_config=True)
        loader = GlobalHydra.instance().config_loader()
        before = HydraConfig.instance().cfg
        assert job_settings_problem(config, jobs, ["seed", "proposer.ckpt"], loader) is None
        assert checked == [(0, missing, "0", True), (0, None, "2", True)]  # the row: each job's own number
        assert HydraConfig.instance().cfg is before  # given back as it was
        assert job_settings_problem(config, [["cascade=nonesuch"]], ["cascade"], loader) is None
        painted = [["cascade=2d3d2d3d", "+painter_run.data.num_points=-5"]]
        assert job_settings_problem(config, painted, [], loader) == (
            "job 0 of the sweep: the Painter's run (the cascade's settings with painter_run's over them): data: "
            "num_points must be an integer >= 1, got -5")
        with open_dict(config):
            config.hydra.launcher._target_ = "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher"
        checked.clear()
        assert job_settings_problem(config, jobs[:1], ["seed"], loader) is None
        assert checked == [(0, missing, "0", False)]
    assert not (tmp_path / "outputs").exists()


def test_jobs_that_would_share_a_run_folder_stop_the_sweep(tmp_path, monkeypatch):
    """``paths.output_dir=<folder>`` (or a fixed ``hydra.sweep.subdir``) on a sweep's command line made
    every job train into that one folder, each over the checkpoints of the job before it."""
    from hydra.core.global_hydra import GlobalHydra

    from mtc.engine.sweep_checks import job_settings_problem

    monkeypatch.setenv("MTC_ROOT", str(tmp_path))
    shared = tmp_path / "out"
    advice = ("each job of a sweep needs a run folder of its own (leave paths.output_dir and hydra.sweep.subdir "
              "out, and every job writes into hydra.sweep.dir/<its number>)")
    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        config = compose("train", overrides=["cascade=3d"], return_hydra_config=True)
        loader = GlobalHydra.instance().config_loader()

        def jobs(*each):
            return [["cascade=3d", f"seed={seed}", *each] for seed in (0, 1)]

        assert job_settings_problem(config, jobs(f"paths.output_dir={shared}"), ["seed"], loader) == (
            f"job 1 of the sweep (seed=1) writes into {shared}, as job 0 of the sweep (seed=0) does: {advice}")
        rows = [[f"+experiment/rows/table1@_global_={row}", f"paths.output_dir={shared}"] for row in ("3d3d", "3d2d3d")]
        assert job_settings_problem(config, rows, ["experiment/rows/table1"], loader).startswith(
            f"job 1 of the sweep (+experiment/rows/table1@_global_=3d2d3d) writes into {shared}, as job 0 of the "
            "sweep (+experiment/rows/table1@_global_=3d3d) does")  # the rows named, not just numbered
        # hydra.sweep.dir holds ${now:...}: a second's tick between two jobs' resolution must not part them
        compose_job = loader.load_sweep_config
        monkeypatch.setattr(loader, "load_sweep_config", lambda *args: (compose_job(*args), time.sleep(1.1))[0])
        fixed_subdir = job_settings_problem(config, [["cascade=3d", "hydra.sweep.subdir=x"],
                                                     ["cascade=3d3d", "hydra.sweep.subdir=x"]], ["cascade"], loader)
        assert fixed_subdir.startswith("job 1 of the sweep (cascade=3d3d) writes into ")
        assert "/x, as job 0" in fixed_subdir
        monkeypatch.setattr(loader, "load_sweep_config", compose_job)
        # a folder per job: Hydra's numbered ones, or the user's own that follow a swept key
        assert job_settings_problem(config, jobs(), ["seed"], loader) is None
        assert job_settings_problem(config, jobs(f"paths.output_dir={shared}/" + "${seed}"), ["seed"], loader) is None
        # seed siblings are composed too: a folder named by the overrides differs by the seed
        by_overrides = jobs("hydra.sweep.subdir=${hydra.job.override_dirname}")
        assert job_settings_problem(config, by_overrides, ["seed"], loader) is None
    assert not shared.exists() and not (tmp_path / "outputs").exists()


def test_sweep_jobs_are_expanded_as_the_basic_sweeper_does():
    from mtc.engine.sweep_checks import sweep_jobs

    assert sweep_jobs(["seed=0,1", "trainer.max_epochs=3"], {"experiment": "a,b"}) == [
        ["experiment=a", "seed=0", "trainer.max_epochs=3"], ["experiment=a", "seed=1", "trainer.max_epochs=3"],
        ["experiment=b", "seed=0", "trainer.max_epochs=3"], ["experiment=b", "seed=1", "trainer.max_epochs=3"]]
    assert sweep_jobs(["recipe.optimizer.lr=interval(0,1)"], None) is None  # judged by its keys instead


def test_swept_keys_come_from_the_command_line_and_the_sweeper_params():
    from mtc.engine.sweep_checks import SLURM_LAUNCHER, resource_sweep_problem, swept_keys

    swept = swept_keys(["trainer.devices=4", "seed=0,1", "+trainer.num_nodes=choice(1,2)"],
                       {"experiment": "a,b", "trainer.max_epochs": "12"})
    assert swept == ["seed", "trainer.num_nodes", "experiment"]
    assert "trainer.num_nodes" in resource_sweep_problem(SLURM_LAUNCHER, swept)
    assert resource_sweep_problem("hydra._internal.core_plugins.basic_launcher.BasicLauncher", swept) is None
    assert resource_sweep_problem(SLURM_LAUNCHER, ["seed", "experiment"]) is None

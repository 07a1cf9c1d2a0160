"""Speed of every cascade, built from the real configs: training and inference scenes/s, per-stage split.

    python scripts/bench_cascade.py [--preset small|paper|paper-synthetic] [--device auto|cpu|cuda]
                                    [--cascades 3d 3d3d 3d2d3d 2d3d2d3d 2d3d_x3] [--steps N] [--warmup N]
                                    [--batch-size B] [--threads T] [--compare | --baseline]
                                    [--markdown] [--json PATH] [--profile DIR]

Each cascade is ``build_model`` of ``conf/train.yaml`` composed with ``cascade=<name>`` and the
preset's overrides (what ``mtc-train`` builds), fed batches made by the preset's real DataModule:

* ``small`` (the default on CPU): the CPU recipe of ``make train`` -- votenet_small, pointnet_small,
  4,096 points, synthetic images at short side ~120 (120 x 160), batch 8. The DataModule generates a
  small synthetic set (16 + 8 scenes) into a scratch folder, so the run touches nothing of the checkout.
* ``paper`` (the default on CUDA): the paper's settings -- votenet, pointnet, DeepLabV3+ on ResNet18
  (output stride 8), 20,000 points, batch 8, the paper's recipe (AdamW, gradient clipping at 10);
  the real scenes of ``../shared/data/sunrgbd_mini`` (730 x 530 images), training images resized to a
  random short side in [480, 600] as the paper's augmentation does, evaluation at native size. Four
  scenes only, so a batch repeats them: scene ``i`` of a batch is ``dataset[SampleKey(i mod n, epoch)]``
  with the epoch advancing at every repeat, i.e. a fresh augmentation and point draw each time.
  A training step of 8 needs ~20 GB of host memory on CPU (the Refiner's 1024-wide point MLP over
  8 x 256 RoIs x 512 points), so on a CPU the paper presets step on 2 unless ``--batch-size`` says
  otherwise.
* ``paper-synthetic``: the paper's settings on synthetic rooms rendered at 530 x 730 (the default on
  CUDA where the sunrgbd_mini scenes are missing).

Measured per cascade (``--steps`` timed steps after ``--warmup`` untimed ones, min and median):

* **training**: one optimiser step of the recipe -- ``training_step`` (forward of every stage, the
  losses, the 2D stages' train mIoU update), backward, gradient clipping, AdamW -- the batch moved
  to the device inside the timed region, as Lightning does it;
* **inference**: :func:`mtc.engine.evaluate.evaluate_once` over one batch -- eval mode, no grad, the
  forward (``recursions`` passes), the final detections (NMS), the 2D heads' mIoU and the AP.

The split times every stage's ``forward`` and ``compute_loss`` by wrapping them (CUDA-synchronised
on a GPU), and inside them the 3D-to-2D fusion map (Seg3Dto2D), the RoI point sampling (Refiner)
and the post-processing (NMS, per 3D stage); "backward + optimizer" is the rest of the step.
Painted cascades (2d3d2d3d, 2d3d_x3) read points painted by a Painter built from the same config
(untrained: speed does not depend on the weights, but the number of boxes NMS sees does), written
into a scratch painter cache as ``mtc-train`` does; their inference table adds the Painter's own
forward on the batch ("Painter (painting)"), which a deployment runs before the cascade, and an
end-to-end rate with it. 2d3d_x3 trains exactly as 2d3d2d3d (one pass): its training figures are
2d3d2d3d's when both are benchmarked.

``--compare`` times the code paths the performance pass replaced (scripts/perf_baseline.py) against
the current ones in the same run, step by step on two copies of each model (alternating which goes
first), and checks that they agree exactly: every training step's loss on CPU (the two copies'
weights stay equal while the paths do; on a GPU the first step's), and every metric of every
inference pass. ``--baseline`` times the old paths alone. ``--profile DIR`` also profiles one
training step and one inference pass of each cascade with torch.profiler (CPU, + CUDA on a GPU) and
cProfile: the top operators and Python functions are printed, the Chrome traces and .pstats files
written to DIR. ``--json PATH`` writes every figure.
Timings on a shared machine are noisy: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import torch
from omegaconf import DictConfig, open_dict

from cascade_timing import (OTHER_INFERENCE, OTHER_TRAIN, PAINTER_ROW, ROI_SAMPLING_ROW, FUSION_ROW, STAGE_LABELS,
                            InferencePasses, Measurement, TrainingSteps, profile_cascade, run_compared, run_steps,
                            same_outputs)
from mtc.data.dataset import SampleKey
from mtc.engine.build import build_datamodule, build_model, build_stage, compose_run
from mtc.engine.machine import describe_machine, machine_summary
from mtc.engine.pointpainting import needs_painting
from mtc.io import atomic_write_text

CASCADES = ("3d", "3d3d", "3d2d3d", "2d3d2d3d", "2d3d_x3")
EXTRA_CASCADES = ("2d", "3d2d")  # the Painter's own run; the first half of 3d2d3d
TRAINS_AS = {"2d3d_x3": "2d3d2d3d"}  # conf/cascade/2d3d_x3.yaml: "Trains exactly as 2d3d2d3d (one pass)"
REPO = Path(__file__).resolve().parents[1]

# The paper's networks and recipe at its sizes: 20,000 points, batch 8, training images at short side
# [480, 600], evaluation at the native size, DeepLabV3+ on ResNet18 (output stride 8) for both 2D stages.
PAPER_SETTINGS = ["data.num_points=20000", "data.batch_size=8", "data.num_workers=0", "data.eval_short_side=null",
                  "data.augmentation.short_side_range=[480,600]", "proposer=votenet", "refiner=pointnet",
                  "recipe=paper", "painter=deeplab", "seg3dto2d=deeplab",  # output stride 8, not the main job's 16
                  "painter/backbone=resnet18", "seg3dto2d/backbone=resnet18"]
SMALL_SYNTHETIC = ["data.synthesize.train=16", "data.synthesize.val=8"]
PRESETS = {
    # conf/train.yaml's defaults are the CPU recipe of `make train`; only the data set is made small.
    "small": [*SMALL_SYNTHETIC, "data.num_workers=0"],
    "paper": ["data=sunrgbd_mini", *PAPER_SETTINGS],
    # The same on synthetic rooms rendered at 530 x 730, for a machine without ../shared/data/sunrgbd_mini.
    "paper-synthetic": [*SMALL_SYNTHETIC, "data.synthesize.height=530", "data.synthesize.width=730", *PAPER_SETTINGS],
}
SYNTHETIC_PRESETS = ("small", "paper-synthetic")  # their data are generated into the scratch folder
MINI_ROOT = REPO.parent / "shared" / "data" / "sunrgbd_mini" / "sunrgbd_trainval"  # conf/data/sunrgbd_mini.yaml's


# -- configuration and data -------------------------------------------------------------------------
def compose_config(cascade: str, preset: str, scratch: Path, extra: list[str] = ()) -> DictConfig:
    """conf/train.yaml with ``cascade=<cascade>``, the preset and ``extra``; paths point into ``scratch``
    (the repository's root for ``paths.root_dir``, so relative data roots resolve as in a run)."""
    overrides = [f"cascade={cascade}", "logger=none", *PRESETS[preset], *extra]
    if preset in SYNTHETIC_PRESETS:
        overrides.append(f"data.root={scratch / 'synthetic' / 'sunrgbd_trainval'}")
    else:
        overrides.append(f"data.point_cache_dir={scratch / 'point_cache'}")
    return compose_run(overrides, root_dir=REPO, output_dir=scratch / "run")


def prepared_datamodule(cfg: DictConfig, scratch: Path, device: torch.device):
    """The configured DataModule with its data on disk (synthesised / cached), set up for fit. A
    painted cascade gets a painter cache painted by a Painter of the same config (returned too)."""
    datamodule = build_datamodule(cfg)
    datamodule.prepare_data()  # synthetic: generate + cache on first use
    if cfg.data._target_.endswith("SUNRGBDDataModule") and not (scratch / "point_cache").is_dir():
        from mtc.data.tools import cache_dataset

        cache_dataset(Path(cfg.data.root), cache_dir=scratch / "point_cache", workers=1)
    painter = None
    if needs_painting(cfg):
        from mtc.engine.paint import paint

        painter = build_stage(cfg, "painter").eval()
        cache_dir = scratch / "painted"
        report = paint(painter, datamodule, cache_dir, device=device, progress=False, source="bench: untrained")
        with open_dict(cfg):
            cfg.data.painter_cache_dir = str(cache_dir)
            cfg.data.painter_channels = report.num_channels
        datamodule = build_datamodule(cfg)
    datamodule.setup("fit")
    return datamodule, painter


def repeated_batches(dataset, collate, batch_size: int, count: int) -> list[dict]:
    """``count`` batches of ``batch_size`` scenes: position ``p`` of the stream is scene ``p mod n`` of
    epoch ``p // n`` -- a training dataset draws fresh augmentation per epoch, an evaluation one
    gives the same scene again (the evaluation's randomness is its sampling seed)."""
    batches = []
    for b in range(count):
        positions = range(b * batch_size, (b + 1) * batch_size)
        batches.append(collate([dataset[SampleKey(p % len(dataset), p // len(dataset))] for p in positions]))
    return batches


# -- reporting ----------------------------------------------------------------------------------------
def part_order(part: str) -> tuple:
    """Rows of the split tables: each stage, what runs inside it, its loss and post-processing, then the rest."""
    tail = ["backward + optimizer", OTHER_TRAIN, OTHER_INFERENCE, PAINTER_ROW]
    if part in tail:
        return (len(STAGE_LABELS), tail.index(part))
    inside = {FUSION_ROW: "Seg3Dto2D", ROI_SAMPLING_ROW: "Refiner"}
    stage = inside.get(part) or part.split(" ")[0]
    rank = list(STAGE_LABELS.values()).index(stage) if stage in STAGE_LABELS.values() else len(STAGE_LABELS)
    return (rank, 0 if part == stage else 1 if part in inside else 2 if part.endswith("loss") else 3)


def rate_cell(measurement: Measurement | None, baseline: Measurement | None = None) -> str:
    if measurement is None:
        return "-"
    cell = f"{measurement.rate():.2f} / {measurement.rate(min(measurement.steps)):.2f}"
    if baseline is not None:
        cell += f" (before {baseline.rate():.2f}: x{baseline.median / measurement.median:.2f})"
    return cell


def print_tables(results: dict, markdown: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    rows = []
    for name, result in results.items():
        train, infer = result.get("train"), result.get("inference")
        note = f" (= {result['train_from']})" if result.get("train_from") else ""
        painter = infer.split().get(PAINTER_ROW) if infer else None
        rows.append([name, rate_cell(train, result.get("train_baseline")) + note,
                     f"{train.median:.2f}" if train else "-",
                     rate_cell(infer, result.get("inference_baseline")), f"{infer.median:.2f}" if infer else "-",
                     f"{infer.batch_size / (infer.median + painter):.2f}" if painter else "-"])
    header = ["cascade", "train scenes/s (median / best)", "train step s", "inference scenes/s (median / best)",
              "inference batch s", "inference incl. Painter scenes/s"]
    tables = [("Throughput", header, rows)]
    for mode in ("train", "inference"):
        names = [n for n, r in results.items() if r.get(mode)]
        if not names:
            continue
        parts = sorted(dict.fromkeys(p for n in names for p in results[n][mode].split()), key=part_order)
        body = []
        for part in parts:
            cells = []
            for n in names:
                measurement = results[n][mode]
                seconds = measurement.split().get(part)
                cells.append("" if not seconds else f"{1e3 * seconds:.0f} ({100 * seconds / measurement.median:.0f}%)")
            body.append([part] + cells)
        tables.append((f"{'Training step' if mode == 'train' else 'Inference'} split, ms per batch "
                       "(median; % of the step)", ["part"] + names, body))
    console = Console(width=200)
    for title, columns, body in tables:
        if markdown:
            print(f"\n**{title}**\n")
            print("| " + " | ".join(columns) + " |")
            print("|" + "---|" * len(columns))
            for row in body:
                print("| " + " | ".join(row) + " |")
        else:
            table = Table(title=title)
            for column in columns:
                table.add_column(column, justify="left" if column in ("cascade", "part") else "right")
            for row in body:
                table.add_row(*row)
            console.print(table)


def machine_line(device: torch.device) -> str:
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    machine = describe_machine()
    if device.type != "cuda":
        machine.pop("gpu", None)  # a CPU run on a GPU machine
    return f"{machine_summary(machine)}, load average {load}"


# -- main ---------------------------------------------------------------------------------------------
def run_cascade(name: str, preset: str, scratch: Path, device: torch.device, steps: int, warmup: int,
                train: bool, extra: list[str] = (), inference: bool = True, mode: str = "current") -> tuple[dict, tuple]:
    """The cascade ``name`` of ``preset`` built and timed: ``({"train": .., "inference": ..}, (model,
    cfg, a training batch, an evaluation batch))`` for profiling. ``mode``: ``current`` code, the
    ``baseline`` (scripts/perf_baseline.py), or ``compare`` -- both, interleaved step by step on two
    copies of the model, adding ``train_baseline`` / ``inference_baseline`` and the ``differences``."""
    import perf_baseline

    cfg = compose_config(name, preset, scratch, list(extra))
    datamodule, painter = prepared_datamodule(cfg, scratch, device)
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    twin = copy.deepcopy(model) if mode == "compare" else None
    batch_size = int(cfg.data.batch_size)
    count = warmup + steps
    train_batches = repeated_batches(datamodule.datasets["train"], datamodule.collate, batch_size, count)
    eval_batches = repeated_batches(datamodule.datasets["val"], datamodule.collate, batch_size, count)
    sizes = sorted({tuple(b["image"].shape[-2:]) for b in train_batches})
    print(f"  {name}: stages {list(model.stages)}, points {tuple(train_batches[0]['points'].shape)}, "
          f"padded training images {sizes}, evaluation {tuple(eval_batches[0]['image'].shape[-2:])}", flush=True)
    if painter is not None:
        painter.to(device)
    result: dict = {}
    phases = [("train", lambda m: TrainingSteps(m, cfg, device), train_batches)] if train else []
    phases += [("inference", lambda m: InferencePasses(m, device, painter), eval_batches)] if inference else []
    for phase, runner, batches in phases:
        if mode == "compare":
            # Both models start each phase with the same weights. On CPU a training step repeats
            # bitwise (tests/test_determinism.py), so the two copies stay equal from step to step
            # unless the code paths differ: every step is checked. On a GPU the backward's atomic
            # adds part them after one step whatever the code: the first step only.
            twin.load_state_dict(model.state_dict())
            checked = 1 if phase == "train" and device.type != "cpu" else None
            result[f"{phase}_baseline"], result[phase], differences = run_compared(
                runner(twin), runner(model), batches, warmup, checked=checked)
            if differences:
                result.setdefault("differences", {})[phase] = differences
        else:
            with perf_baseline.installed() if mode == "baseline" else contextlib.nullcontext():
                result[phase] = run_steps(runner(model), batches, warmup)
    return result, (model, cfg, train_batches[-1], eval_batches[-1])


def default_steps(device: torch.device, preset: str) -> int:
    """Timed steps: 10 on a GPU; on CPU 2 (small) or 1 (paper: about a minute each), which keeps
    ``make bench`` (this script, then bench_loader.py) to a few minutes on the 2-core development machine."""
    return 10 if device.type == "cuda" else 2 if preset == "small" else 1


def default_warmup(device: torch.device) -> int:
    return 3 if device.type == "cuda" else 1


# Scenes per training step of the paper presets on a CPU: a step of the paper's 8 needs ~20 GB of host
# memory (the Refiner's 1024-wide point MLP over 8 x 256 RoIs x 512 points and its gradients), and the
# kernel's OOM killer ended it on the 24 GB development machines; per scene the CPU rate hardly depends
# on the batch.
CPU_PAPER_BATCH = 2


def default_batch_size(device: torch.device, preset: str) -> int | None:
    """The batch when none is given: the preset's own (None), but CPU_PAPER_BATCH for a paper preset
    on a CPU."""
    return CPU_PAPER_BATCH if device.type != "cuda" and preset.startswith("paper") else None


def default_preset(device: torch.device) -> str:
    """small on CPU; on CUDA paper, or paper-synthetic where the sunrgbd_mini scenes are missing."""
    if device.type != "cuda":
        return "small"
    if MINI_ROOT.is_dir():
        return "paper"
    print(f"{MINI_ROOT} is missing: the paper's settings on synthetic rooms (--preset paper-synthetic)")
    return "paper-synthetic"


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="small (default on CPU) | paper (default on CUDA) | paper-synthetic")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--cascades", nargs="+", default=list(CASCADES), choices=CASCADES + EXTRA_CASCADES)
    parser.add_argument("--steps", type=int, default=None,
                        help="timed steps per cascade and mode (default: 10 on CUDA; 2 small / 1 paper on CPU)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed steps first (default: 3 CUDA, 1 CPU)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--deterministic", action="store_true",
                        help="torch.use_deterministic_algorithms(True, warn_only=True), as trainer.deterministic=warn "
                             "sets it: what reproducible training costs")
    parser.add_argument("--keep-memory-unfilled", action="store_true",
                        help="with --deterministic: torch.utils.deterministic.fill_uninitialized_memory = False "
                             "(PyTorch otherwise fills every new tensor with NaN in deterministic mode)")
    parser.add_argument("--no-train", action="store_true", help="inference only")
    parser.add_argument("--markdown", action="store_true", help="markdown tables instead of rich ones")
    parser.add_argument("--json", type=Path, default=None, help="write every figure to this file")
    parser.add_argument("--profile", type=Path, default=None, metavar="DIR",
                        help="also profile one training step and one inference pass per cascade")
    parser.add_argument("--batch-size", type=int, default=None,
                        help=f"scenes per batch (default: the preset's 8, but {CPU_PAPER_BATCH} for a paper preset "
                             "on CPU, where a training step of 8 needs ~20 GB of host memory)")
    parser.add_argument("--override", nargs="*", default=[], help="extra Hydra overrides for every cascade")
    code = parser.add_mutually_exclusive_group()
    code.add_argument("--baseline", action="store_true",
                      help="time the code paths before the performance pass (scripts/perf_baseline.py) instead")
    code.add_argument("--compare", action="store_true",
                      help="time the baseline and the current code step by step in the same run, check that "
                           "they give the same losses and metrics, and print the speed-ups")
    args = parser.parse_args(argv)

    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False on this machine")
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
                          else "cpu")
    preset = args.preset or default_preset(device)
    if preset == "paper" and not MINI_ROOT.is_dir():
        parser.error(f"--preset paper reads the real scenes of {MINI_ROOT}, which is missing: use "
                     "--preset paper-synthetic (the same settings on synthetic rooms at 530 x 730)")
    steps = args.steps or default_steps(device, preset)
    warmup = args.warmup if args.warmup is not None else default_warmup(device)
    batch_size = args.batch_size or default_batch_size(device, preset)
    if steps < 1 or warmup < 0:
        parser.error("--steps must be >= 1 and --warmup >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.keep_memory_unfilled and not args.deterministic:
        parser.error("--keep-memory-unfilled goes with --deterministic (only deterministic mode fills memory)")
    if args.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.utils.deterministic.fill_uninitialized_memory = not args.keep_memory_unfilled
    warnings.filterwarnings("ignore", message=".*self.log.*")  # training_step logs; no Trainer here
    print(f"preset {preset}, device {device}, {steps} timed + {warmup} warm-up steps"
          f"{', deterministic algorithms' if args.deterministic else ''}"
          f"{' (memory left unfilled)' if args.keep_memory_unfilled else ''}"
          f"{f', batch {batch_size}' if batch_size else ''}; {machine_line(device)}",
          flush=True)

    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="mtc_bench_") as scratch:
        for name in args.cascades:
            trains_as = TRAINS_AS.get(name)
            reuse = trains_as in results and "train" in results[trains_as]
            extra = list(args.override) + ([f"data.batch_size={batch_size}"] if batch_size else [])
            mode = "compare" if args.compare else "baseline" if args.baseline else "current"
            result, profiled = run_cascade(name, preset, Path(scratch), device, steps, warmup,
                                           train=not args.no_train and not reuse, extra=extra, mode=mode)
            for phase, differences in result.get("differences", {}).items():
                index, before, after = differences[0]
                keys = ([k for k in before if not same_outputs(before[k], after[k])] if isinstance(before, dict)
                        else f"loss {before!r} vs {after!r}")
                print(f"  {name} {phase}: the baseline and the current code DIFFER at steps "
                      f"{[i for i, _, _ in differences]} (step {index}: {keys})", flush=True)
            if reuse:
                result["train_from"] = trains_as
                for key in ("train", "train_baseline"):
                    if key in results[trains_as]:
                        result[key] = results[trains_as][key]
            results[name] = result
            print(f"  {name}: " + ", ".join(f"{phase} {m.rate():.2f} scenes/s ({m.median:.2f} s a batch)"
                                             for phase, m in result.items() if isinstance(m, Measurement)), flush=True)
            if args.profile:
                profile_cascade(name, *profiled, device, args.profile)
    print(f"\nload average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    print_tables(results, args.markdown)
    if args.json:
        payload = {"preset": preset, "device": str(device), "machine": machine_line(device),
                   "deterministic": args.deterministic, "memory_unfilled": args.keep_memory_unfilled,
                   "date": time.strftime("%Y-%m-%d %H:%M"),
                   "cascades": {n: {k: (v.as_dict() if isinstance(v, Measurement) else v) for k, v in r.items()}
                                for n, r in results.items()}}
        atomic_write_text(args.json, json.dumps(payload, indent=2))
    return results


if __name__ == "__main__":
    main()

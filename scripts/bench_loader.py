"""Is data loading ever the bottleneck? DataLoader throughput of the training DataModule against the
training step rate of the full cascade 2d3d2d3d, measured in the same run (target: loader >= 3x).

    python scripts/bench_loader.py [--preset small paper] [--workers 4] [--batches 24] [--device cpu|cuda]
                                   [--steps N] [--no-step]

Per preset (scripts/bench_cascade.py's: ``small`` -- the synthetic data of the CPU recipe, 4,096
points, short side ~120; ``paper`` -- the sunrgbd_mini scenes at 20,000 points, short side [480, 600],
point and painter caches as ``mtc-data cache`` / ``mtc-train`` write them; ``paper-synthetic`` -- the
same on synthetic rooms at 530 x 730): the 2d3d2d3d configuration
with ``data.num_workers=<workers>``, so the samples are painted, augmented and collated exactly as in
training, through ``datamodule.train_dataloader()`` (its sampler, collator, workers, pinning). The
training split is repeated to ``--batches`` batches (``dataset.scene_ids`` lists a scene as often as
needed; the loader's sampler shuffles them). The rate is the steady state: from the arrival of batch
``workers`` (by then every worker has started and handed in its first batch) to the last one.

The step rate is bench_cascade's training step (forward, backward, AdamW) of 2d3d2d3d on that preset.
On this 2-core machine the loader is measured alone: during training its workers share the two
cores with the step, so the ratio is an upper bound there; on a GPU machine the step runs on the GPU.
"""

from __future__ import annotations

import argparse
import copy
import os
import tempfile
import time
import warnings
from pathlib import Path

import torch

from bench_cascade import (CPU_PAPER_BATCH, PRESETS, compose_config, default_batch_size, default_preset, default_steps,
                           default_warmup, machine_line, prepared_datamodule, run_cascade)

TARGET_RATIO = 3.0
CASCADE = "2d3d2d3d"


def loader_throughput(preset: str, scratch: Path, device: torch.device, workers: int, batches: int) -> dict:
    """Scenes/s through the training DataLoader of 2d3d2d3d on ``preset`` (module doc)."""
    cfg = compose_config(CASCADE, preset, scratch, [f"data.num_workers={workers}"])
    datamodule, _ = prepared_datamodule(cfg, scratch, device)
    batch_size = int(cfg.data.batch_size)
    dataset = copy.copy(datamodule.datasets["train"])
    scenes = list(dataset.scene_ids)
    dataset.scene_ids = [scenes[i % len(scenes)] for i in range(batches * batch_size)]
    datamodule.datasets["train"] = dataset
    loader = datamodule.train_dataloader()
    arrivals = []
    start = time.perf_counter()
    for batch in loader:
        arrivals.append(time.perf_counter())
    first = min(workers, len(arrivals) - 2)
    steady = (len(arrivals) - 1 - first) * batch_size / (arrivals[-1] - arrivals[first])
    return {"preset": preset, "workers": workers, "batch_size": batch_size, "batches": len(arrivals),
            "points": tuple(batch["points"].shape), "first_batch_s": arrivals[0] - start,
            "scenes_per_s": steady, "scenes_per_s_with_startup": len(arrivals) * batch_size / (arrivals[-1] - start)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", nargs="+", default=None, choices=sorted(PRESETS),
                        help="default: small on CPU, paper on CUDA (paper-synthetic without sunrgbd_mini)")
    parser.add_argument("--workers", type=int, default=4)
    parser.add_argument("--batches", type=int, default=24, help="batches per measured pass")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    parser.add_argument("--steps", type=int, default=None, help="timed training steps (bench_cascade's default)")
    parser.add_argument("--no-step", action="store_true", help="the loader only, no training step rate")
    parser.add_argument("--step-batch-size", type=int, default=None,
                        help=f"batch of the timed training steps (default: the preset's 8, but {CPU_PAPER_BATCH} for "
                             "a paper preset on CPU, where a step of 8 needs ~20 GB of host memory)")
    args = parser.parse_args(argv)
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch.cuda.is_available() is False on this machine")
    if args.workers < 1 or args.batches <= args.workers + 1:
        parser.error("--workers must be >= 1 and --batches > workers + 1 (the first `workers` batches are start-up)")
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available())
                          else "cpu")
    presets = args.preset or [default_preset(device)]
    warnings.filterwarnings("ignore", message=".*self.log.*")
    warnings.filterwarnings("ignore", message=".*worker processes in total.*")  # 4 workers on 2 cores: asked for
    print(f"{machine_line(device)}", flush=True)
    lines = []
    for preset in presets:
        with tempfile.TemporaryDirectory(prefix="mtc_bench_loader_") as scratch:
            loader = loader_throughput(preset, Path(scratch), device, args.workers, args.batches)
            line = (f"{preset:>5}: loader {loader['scenes_per_s']:6.1f} scenes/s ({args.workers} workers, batch "
                    f"{loader['batch_size']}, points {loader['points']}; {loader['scenes_per_s_with_startup']:.1f} "
                    f"with start-up, first batch after {loader['first_batch_s']:.1f} s)")
            if not args.no_step:
                steps = args.steps or default_steps(device, preset)
                warmup = default_warmup(device)
                step_batch = args.step_batch_size or default_batch_size(device, preset)
                extra = [f"data.batch_size={step_batch}"] if step_batch else []
                result, _ = run_cascade(CASCADE, preset, Path(scratch), device, steps, warmup, train=True,
                                        inference=False, extra=extra)
                step_rate = result["train"].rate()
                ratio = loader["scenes_per_s"] / step_rate
                verdict = "ok" if ratio >= TARGET_RATIO else f"BELOW the {TARGET_RATIO:.0f}x target"
                line += (f"\n       {CASCADE} training {step_rate:6.2f} scenes/s (median of {steps} steps of "
                         f"{result['train'].batch_size}, {result['train'].median:.1f} s a step) -> loader / step = "
                         f"{ratio:.1f}x ({verdict})")
            lines.append(line)
            print(line, flush=True)
    print(f"load average after: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


if __name__ == "__main__":
    main()

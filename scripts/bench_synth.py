"""Benchmark the synthetic SUN RGB-D generator on ONE core: prints scenes/s, never asserts.

    python scripts/bench_synth.py [--scenes 40] [--repeat 3] [--height 240] [--width 320]

Prints (1) generation alone (``generate_scene``), (2) generation + writing (``generate_dataset``
with one worker, uncompressed and compressed depth files), each the best of ``--repeat`` runs
(other processes on a shared machine only ever slow a run down), (3) the ray caster against the
brute-force reference ``cast_scene_reference`` on the same layouts (ratio from the same run) and
(4) a per-stage breakdown of a scene's time, so optimisation targets the stage that costs.
"""

from __future__ import annotations

import os

# One core: pin the process and keep every library single-threaded before numpy/torch load.
for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(variable, "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from mtc.data.synth import generate_dataset, generate_scene, scene_rng  # noqa: E402
from mtc.data.synth import scene as scene_module  # noqa: E402
from mtc.data.synth.render import cast_scene, cast_scene_reference  # noqa: E402
from mtc.data.synth.rooms import sample_layout  # noqa: E402


def stage_breakdown(count: int, height: int, width: int) -> dict[str, float]:
    """Mean CPU seconds per stage of the scene pipeline, timed through its stage hook."""
    totals: dict[str, float] = defaultdict(float)
    for index in range(count):
        clock = time.process_time()

        def stage_done(name: str) -> None:
            nonlocal clock
            now = time.process_time()
            totals[name] += now - clock
            clock = now

        scene_module._generate(scene_rng(12345, index), height, width, stage_done)
    return {name: total / count for name, total in totals.items()}


def best_seconds(function, repeat: int) -> tuple[float, float]:
    """Best (wall, CPU) seconds of ``repeat`` runs; CPU time is this process's own, which other
    processes on a shared machine inflate far less than the wall clock."""
    walls, cpus = [], []
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        function()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return min(walls), min(cpus)


def rate(n: int, seconds: tuple[float, float]) -> str:
    wall, cpu = seconds
    return f"{n / wall:6.1f} scenes/s wall ({1000 * wall / n:.1f} ms/scene), {n / cpu:6.1f} scenes/s CPU time"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    args = parser.parse_args()
    if args.scenes < 2:  # a dataset has a training and a validation split of at least one scene each
        parser.error(f"--scenes must be at least 2, got {args.scenes}")
    n, height, width = args.scenes, args.height, args.width
    print(f"synthetic SUN RGB-D benchmark, {height}x{width}, {n} scenes, best of {args.repeat}, 1 core "
          f"(affinity {sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")

    generate_scene(scene_rng(0, 0), height, width)  # warm-up (imports, caches)
    points = [len(generate_scene(scene_rng(0, i), height, width).points) for i in range(n)]
    seconds = best_seconds(lambda: [generate_scene(scene_rng(0, i), height, width) for i in range(n)], args.repeat)
    print(f"generation alone:                    {rate(n, seconds)}; {np.mean(points):.0f} points/scene")

    with tempfile.TemporaryDirectory() as folder:
        for compress in (False, True):
            out = Path(folder) / f"synth_{int(compress)}"
            seconds = best_seconds(lambda: generate_dataset(out, n - 1, 1, seed=0, height=height, width=width,
                                                            compress=compress, overwrite=True), args.repeat)
            megabytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 2**20
            label = "compressed" if compress else "uncompressed"
            print(f"generation + writing ({label:>12}): {rate(n, seconds)}; {megabytes / n:.2f} MiB/scene")

    layouts = [sample_layout(scene_rng(1, i), height, width) for i in range(min(n, 10))]
    fast = best_seconds(lambda: [cast_scene(layout, height, width) for layout in layouts], args.repeat)[1]
    reference = best_seconds(lambda: [cast_scene_reference(layout, height, width) for layout in layouts], 1)[1]
    print(f"ray cast (CPU time): {1000 * fast / len(layouts):.1f} ms/scene vs brute-force reference "
          f"{1000 * reference / len(layouts):.1f} ms/scene: {reference / fast:.1f}x faster")

    stages = stage_breakdown(min(n, 20), height, width)
    total = sum(stages.values())
    print(f"stage breakdown (CPU ms/scene, one pass, total {1000 * total:.1f}):")
    for name, value in stages.items():
        print(f"  {name:<14} {1000 * value:6.1f}  ({100 * value / total:4.1f} %)")


if __name__ == "__main__":
    main()

"""Benchmark of mtc.ops on the CPU (prints figures; asserts nothing but equal answers).

Targets (2-core CPU): batch 8 x 20,000 points -> 2,048 furthest-point samples <= 0.5 s; ball
query (radius 0.2, k = 64, 2,048 centres over 20,000 points, batch 8) <= 0.5 s; each >= 20x faster
than a naive pure-torch per-centre Python loop, measured side by side in this one run.

    python scripts/bench_ops.py [--root ROOT] [--repeats 3] [--no-compile]
    python scripts/bench_ops.py --paper-layers [--device cuda|cpu] [--repeats 3]

``--paper-layers``: the torch path (the one CUDA tensors take) at each sampling and grouping call of
the paper's VoteNet forward (conf/proposer/votenet.yaml, batch 8 x 20,000 points), on ``--device``:
milliseconds per call and microseconds per furthest-point step, and on CUDA the same sampling
by ``backend="cuda_graph"`` (one captured CUDA graph replayed a call; same indices?), and the kernels
a step launches. A step is a handful of tiny kernels over B x N values, so on a GPU their launch
cost, not the arithmetic, may set the time: the graph replay shows how much of the eager time that is.

Clouds: the four real SUN RGB-D scenes, each subsampled twice (without replacement) to 20,000
points -- real neighbour counts, unlike uniform random clouds. Ball-query centres are the FPS
picks. Slow baselines are timed on a subset and extrapolated linearly (printed as such). Every
figure is the minimum over the repeats (the shared machine is noisy), the median beside it.
Compile times are measured in subprocesses with an empty numba cache ("cold") and then with that
cache filled ("cached": what every later process pays on its first call).
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numba
import numpy as np
import torch

from mtc.data.sunrgbd import SUNRGBDReader
from mtc.ops import _cpu_kernels, ball_query, furthest_point_sample, three_nn
from mtc.ops.sampling import _FPS_LEAF_SIZE, run_tasks

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sunrgbd_mini" / "sunrgbd_trainval"
BATCH, POINTS, SAMPLES, RADIUS, K = 8, 20_000, 2_048, 0.2, 64


# ------------------------------------------------------------------------------------------
# Naive baselines: what one writes without kernels (a Python loop per cloud and per step/centre)
# ------------------------------------------------------------------------------------------

def naive_fps(xyz: torch.Tensor, num_samples: int) -> torch.Tensor:
    out = torch.zeros((xyz.shape[0], num_samples), dtype=torch.int64)
    for b in range(xyz.shape[0]):
        min_distance = torch.full((xyz.shape[1],), 1e10)
        last = 0
        for j in range(1, num_samples):
            min_distance = torch.minimum(min_distance, ((xyz[b] - xyz[b, last]) ** 2).sum(-1))
            last = int(min_distance.argmax())
            out[b, j] = last
    return out


def naive_ball_query(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    out = torch.zeros((*centres.shape[:2], k), dtype=torch.int64)
    for b in range(centres.shape[0]):
        for s in range(centres.shape[1]):
            hits = torch.nonzero(((xyz[b] - centres[b, s]) ** 2).sum(-1) < radius * radius)[:k, 0]
            if len(hits):
                out[b, s] = hits[0]
                out[b, s, :len(hits)] = hits
    return out


def naive_three_nn(unknown: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    out = torch.zeros((*unknown.shape[:2], 3), dtype=torch.int64)
    for b in range(unknown.shape[0]):
        for i in range(unknown.shape[1]):
            out[b, i] = ((known[b] - unknown[b, i]) ** 2).sum(-1).topk(3, largest=False).indices
    return out


# ------------------------------------------------------------------------------------------
# The other CPU strategies tried: numba prange instead of the thread pool, and no pruning
# ------------------------------------------------------------------------------------------

@numba.njit(parallel=True)
def fps_prange(xyz, num_samples, leaf_size):
    out = np.zeros((xyz.shape[0], num_samples), dtype=np.int64)
    for b in numba.prange(xyz.shape[0]):
        _cpu_kernels.fps_cloud(xyz[b], leaf_size, out[b])
    return out


def fps_numba(xyz: np.ndarray, num_samples: int, leaf_size: int, brute: bool = False) -> np.ndarray:
    out = np.zeros((xyz.shape[0], num_samples), dtype=np.int64)
    if brute:
        run_tasks([functools.partial(_cpu_kernels.fps_cloud_brute, xyz[b], out[b]) for b in range(len(xyz))])
    else:
        run_tasks([functools.partial(_cpu_kernels.fps_cloud, xyz[b], leaf_size, out[b]) for b in range(len(xyz))])
    return out


def ball_query_brute(xyz: np.ndarray, centres: np.ndarray, radius2, k: int) -> np.ndarray:
    out = np.zeros((*centres.shape[:2], k), dtype=np.int64)
    run_tasks([functools.partial(_cpu_kernels.ball_query_centres_brute, xyz[b], centres[b, s:s + 256], radius2,
                                 out[b, s:s + 256])
               for b in range(len(xyz)) for s in range(0, centres.shape[1], 256)])
    return out


@numba.njit(parallel=True)
def ball_query_prange(xyz, centres, radius2, cell, k, max_cells):
    batch, n_centres = centres.shape[0], centres.shape[1]
    out = np.zeros((batch, n_centres, k), dtype=np.int64)
    for b in range(batch):
        origin, cell_b, dims, order, cell_start = _cpu_kernels.build_grid(xyz[b], cell, max_cells)
        for s in numba.prange(n_centres):
            _cpu_kernels.ball_query_centres(xyz[b], origin, cell_b, dims, order, cell_start,
                                            centres[b, s:s + 1], radius2, out[b, s:s + 1])
    return out


# ------------------------------------------------------------------------------------------

def timed(function, repeats: int) -> tuple[list[float], object]:
    result = function()  # warm-up: compilation, allocator
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return times, result


def timed_torch(function, repeats: int) -> tuple[list[float], object, int]:
    """Pure-torch code at torch's default thread count and at 1 thread: the faster of the two.

    On a busy 2-core machine OpenMP's two threads can wait on each other for milliseconds per
    op, which would inflate the baselines (and flatter the kernels); 1 thread is then faster.
    """
    default = torch.get_num_threads()
    best = None
    for threads in sorted({default, 1}, reverse=True):
        torch.set_num_threads(threads)
        try:
            times, result = timed(function, repeats)
        finally:
            torch.set_num_threads(default)
        if best is None or min(times) < min(best[0]):
            best = (times, result, threads)
    return best


def report(name: str, seconds: list[float], scale: float = 1.0, baseline: float | None = None,
           note: str = "") -> float:
    best = min(seconds) * scale
    text = f"  {name:<44} {best * 1e3:10.1f} ms  (median {statistics.median(seconds) * scale * 1e3:10.1f})"
    if baseline is not None:
        text += f"  {baseline / best:7.1f}x vs naive"
    print(text + (f"  [{note}]" if note else ""))
    return best


def load_clouds(root: Path) -> np.ndarray:
    reader = SUNRGBDReader(root)
    rng = np.random.default_rng(0)
    clouds = []
    for b in range(BATCH):
        cloud = reader.read_scene(str(b % 4 + 1)).points[:, :3]
        clouds.append(cloud[rng.choice(len(cloud), POINTS, replace=False)])
    return np.ascontiguousarray(np.stack(clouds), dtype=np.float32)


COMPILE_SNIPPET = textwrap.dedent("""
    import time, numpy as np, torch
    t0 = time.perf_counter()
    from mtc.ops import ball_query, furthest_point_sample, three_nn
    x = torch.from_numpy(np.random.default_rng(0).uniform(size=(2, 500, 3)).astype(np.float32))
    times = {}
    for name, call in [("furthest_point_sample", lambda: furthest_point_sample(x, 64)),
                       ("ball_query", lambda: ball_query(x, x[:, :64], 0.2, 16)),
                       ("three_nn", lambda: three_nn(x, x[:, :64]))]:
        start = time.perf_counter(); call(); times[name] = time.perf_counter() - start
    print(" ".join(f"{k}={v:.2f}" for k, v in times.items()))
""")


def compile_times() -> None:
    print("\nnumba first call per op (float32), fresh processes (the first op also pays numba's start-up):")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold (empty cache, compiles)", "cached (loads the cache)"):
            result = subprocess.run([sys.executable, "-c", COMPILE_SNIPPET], env=env, capture_output=True,
                                    text=True, check=True)
            print(f"  {label:<32} {result.stdout.strip()}  (seconds)")


# The paper VoteNet's furthest-point sampling calls: the backbone's four set abstractions
# (num_points of conf/proposer/votenet.yaml, each over the previous level's picks) and the
# proposal head's 256 from the 1,024 votes -- 4,096 sequential steps a forward.
PAPER_SAMPLING = [(20_000, 2_048), (2_048, 1_024), (1_024, 512), (512, 256), (1_024, 256)]
PAPER_GROUPING = [(20_000, 2_048, 0.2, 64), (2_048, 1_024, 0.4, 32), (1_024, 512, 0.8, 16), (512, 256, 1.2, 16),
                  (1_024, 256, 0.3, 16)]


def timed_device(function, repeats: int, device: torch.device) -> tuple[list[float], object]:
    def synchronised():
        result = function()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return result
    return timed(synchronised, repeats)


def kernels_per_step(xyz: torch.Tensor) -> float:
    """CUDA kernels one furthest-point step launches (profiled over 64 steps)."""
    from torch.profiler import ProfilerActivity, profile

    from mtc.ops.sampling import _furthest_point_sample_torch

    _furthest_point_sample_torch(xyz, 65)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        _furthest_point_sample_torch(xyz, 65)
        torch.cuda.synchronize()
    kernels = [event for event in prof.events() if event.device_type == torch.autograd.DeviceType.CUDA]
    return len(kernels) / 64


def paper_layers(xyz_np: np.ndarray, device: torch.device, repeats: int) -> None:
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"the paper VoteNet's sampling and grouping, torch path, batch {BATCH}, on {device} ({name})")
    clouds = torch.from_numpy(xyz_np).to(device)
    total_eager = total_graph = 0.0
    print("\nfurthest_point_sample (N -> samples): eager ms, us a step"
          + ("; backend cuda_graph: ms, x faster, same indices" if device.type == "cuda" else ""))
    for points, samples in PAPER_SAMPLING:
        x = clouds[:, :points].contiguous()
        times, eager = timed_device(lambda: furthest_point_sample(x, samples, backend="torch"), repeats, device)
        best = min(times)
        total_eager += best
        text = f"  {points:>6} -> {samples:>5}  {best * 1e3:9.1f} ms  {best / (samples - 1) * 1e6:7.1f} us a step"
        if device.type == "cuda":
            try:  # the library's backend: a copy in, the replay, a copy out (its capture in the warm-up)
                graph_times, out = timed_device(lambda: furthest_point_sample(x, samples, backend="cuda_graph"),
                                                repeats, device)
                graph_best = min(graph_times)
                total_graph += graph_best
                text += f"  | graph {graph_best * 1e3:8.1f} ms  x{best / graph_best:5.1f}  {torch.equal(out, eager)}"
            except Exception as error:  # a figure, not a test: say why and go on
                text += f"  | graph capture failed: {type(error).__name__}: {error}"
        print(text)
    print(f"  a forward's 4,096 steps: {total_eager * 1e3:.1f} ms eager"
          + (f", {total_graph * 1e3:.1f} ms as graphs" if total_graph else ""))
    if device.type == "cuda":
        try:
            print(f"  kernels a step launches: {kernels_per_step(clouds):.1f}")
        except Exception as error:
            print(f"  kernels a step: the profiler failed ({type(error).__name__}: {error})")
    print("\nball_query (N points, centres, radius, k): ms")
    total = 0.0
    for points, centres, radius, k in PAPER_GROUPING:
        x = clouds[:, :points].contiguous()
        c = clouds[:, :centres].contiguous()
        times, _ = timed_device(lambda: ball_query(x, c, radius, k, backend="torch"), repeats, device)
        total += min(times)
        print(f"  {points:>6} {centres:>5} {radius:4.1f} {k:3d}  {min(times) * 1e3:9.1f} ms")
    print(f"  a forward's five: {total * 1e3:.1f} ms")
    times, _ = timed_device(lambda: three_nn(clouds[:, :1024].contiguous(), clouds[:, :512].contiguous(),
                                             backend="torch"), repeats, device)
    print(f"\nthree_nn (1,024 unknown x 512 known, the larger feature propagation): {min(times) * 1e3:.1f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-compile", action="store_true", help="skip the compile-time subprocesses")
    parser.add_argument("--paper-layers", action="store_true",
                        help="the torch path at the paper VoteNet's call sizes on --device (see the docstring)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="for --paper-layers")
    args = parser.parse_args()
    if args.paper_layers:
        if args.device == "cuda" and not torch.cuda.is_available():
            parser.error("--device cuda: no CUDA device here")
        paper_layers(load_clouds(args.root), torch.device(args.device), args.repeats)
        return

    print(f"torch {torch.__version__}, numba {numba.__version__}, torch threads {torch.get_num_threads()}, "
          f"CPU cores {os.cpu_count()}, load average at start {os.getloadavg()[0]:.2f}")
    xyz_np = load_clouds(args.root)
    xyz = torch.from_numpy(xyz_np)
    repeats = args.repeats

    # --- furthest point sampling -----------------------------------------------------------
    print(f"\nfurthest_point_sample: {BATCH} x {POINTS} points -> {SAMPLES}")
    naive_steps = 128
    t, naive, threads = timed_torch(lambda: naive_fps(xyz[:1], naive_steps), 1)
    scale = BATCH * (SAMPLES - 1) / (naive_steps - 1)
    naive_fps_s = report("naive torch loop (per cloud, per step)", t, scale,
                         note=f"1 cloud x {naive_steps} steps, x{scale:.0f} extrapolated, {threads} thread(s)")
    torch_steps = 256
    t, torch_out, threads = timed_torch(lambda: furthest_point_sample(xyz, torch_steps, backend="torch"), 1)
    report("torch path (the GPU path, run on CPU)", t, (SAMPLES - 1) / (torch_steps - 1), naive_fps_s,
           note=f"{torch_steps} steps, extrapolated, {threads} thread(s)")
    t, brute = timed(lambda: fps_numba(xyz_np, SAMPLES, 0, brute=True), repeats)
    report("numba reference loop, no pruning", t, baseline=naive_fps_s)
    for leaf in (32, 64, 128, 256):
        t, pruned = timed(lambda: fps_numba(xyz_np, SAMPLES, leaf), repeats)
        report(f"numba k-d pruned, leaf {leaf}, thread pool", t, baseline=naive_fps_s)
        assert np.array_equal(pruned, brute)
    t, pranged = timed(lambda: fps_prange(xyz_np, SAMPLES, _FPS_LEAF_SIZE), repeats)
    report(f"numba k-d pruned, leaf {_FPS_LEAF_SIZE}, prange", t, baseline=naive_fps_s)
    t, chosen = timed(lambda: furthest_point_sample(xyz, SAMPLES), repeats)
    report("furthest_point_sample (auto -> numba)", t, baseline=naive_fps_s)
    same = (np.array_equal(chosen.numpy(), brute) and np.array_equal(pranged, brute)
            and np.array_equal(torch_out.numpy(), brute[:, :torch_steps])
            and np.array_equal(naive.numpy(), brute[:1, :naive_steps]))
    print(f"  identical indices on all paths (prefixes where extrapolated): {same}")

    # --- ball query --------------------------------------------------------------------------
    centres = torch.gather(xyz, 1, chosen[..., None].expand(-1, -1, 3)).contiguous()
    centres_np = centres.numpy()
    radius2 = np.float32(np.float32(RADIUS) * np.float32(RADIUS))
    print(f"\nball_query: radius {RADIUS}, k {K}, {SAMPLES} centres (the FPS picks) over {POINTS} points, "
          f"batch {BATCH}")
    naive_centres = 256
    t, naive, threads = timed_torch(lambda: naive_ball_query(xyz[:1], centres[:1, :naive_centres], RADIUS, K), 1)
    scale = BATCH * SAMPLES / naive_centres
    naive_bq_s = report("naive torch loop (per centre)", t, scale,
                        note=f"1 cloud x {naive_centres} centres, x{scale:.0f} extrapolated, {threads} thread(s)")
    torch_centres = 256
    t, torch_out, threads = timed_torch(
        lambda: ball_query(xyz, centres[:, :torch_centres], RADIUS, K, backend="torch"), 1)
    report("torch path (the GPU path, run on CPU)", t, SAMPLES / torch_centres, naive_bq_s,
           note=f"{torch_centres} centres a cloud, extrapolated, {threads} thread(s)")
    t, brute = timed(lambda: ball_query_brute(xyz_np, centres_np, radius2, K), repeats)
    report("numba reference loop (scan, stop at k)", t, baseline=naive_bq_s)
    cell = RADIUS * (1 + 1e-5)
    t, pranged = timed(lambda: ball_query_prange(xyz_np, centres_np, radius2, cell, K, 8 * POINTS), repeats)
    report("numba grid, prange", t, baseline=naive_bq_s)
    t, chosen_bq = timed(lambda: ball_query(xyz, centres, RADIUS, K), repeats)
    report("ball_query (auto -> numba grid, thread pool)", t, baseline=naive_bq_s)
    same = (np.array_equal(chosen_bq.numpy(), brute) and np.array_equal(pranged, brute)
            and np.array_equal(torch_out.numpy(), brute[:, :torch_centres])
            and np.array_equal(naive.numpy(), brute[:1, :naive_centres]))
    print(f"  identical indices on all paths (prefixes where extrapolated): {same}")
    counts = (chosen_bq != chosen_bq[..., :1]).sum(-1) + 1
    print(f"  neighbours found per centre: mean {counts.float().mean():.1f}, "
          f"{(counts == K).float().mean() * 100:.0f}% of centres hit the cap k = {K}")

    # --- three nn -------------------------------------------------------------------------------
    print(f"\nthree_nn: {BATCH} x 1024 unknown x 256 known")
    unknown, known = centres[:, :1024].contiguous(), centres[:, :256].contiguous()
    t, naive, threads = timed_torch(lambda: naive_three_nn(unknown[:1, :256], known[:1]), 1)
    naive_nn_s = report("naive torch loop (per point)", t, BATCH * 4,
                        note=f"1 cloud x 256 points, x32 extrapolated, {threads} thread(s)")
    t, torch_nn, threads = timed_torch(lambda: three_nn(unknown, known, backend="torch"), repeats)
    report("torch path (the GPU path, run on CPU)", t, baseline=naive_nn_s, note=f"{threads} thread(s)")
    t, numba_nn = timed(lambda: three_nn(unknown, known), repeats)
    report("three_nn (auto -> numba)", t, baseline=naive_nn_s)
    same = torch.equal(torch_nn[1], numba_nn[1]) and torch.equal(torch_nn[0], numba_nn[0])
    # the naive loop's topk has no tie order and its sum rounds differently: compare sets only
    same_sets = torch.equal(naive.sort(-1).values, numba_nn[1][:1, :256].sort(-1).values)
    print(f"  torch == numba (distances and indices): {same}; naive neighbour sets equal: {same_sets}")

    if not args.no_compile:
        compile_times()
    print(f"\nload average at end {os.getloadavg()[0]:.2f} (2 cores: above ~1 other work competes)")


if __name__ == "__main__":
    main()

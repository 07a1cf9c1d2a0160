"""Furthest point sampling, and the argument checks and backend choice shared by :mod:`mtc.ops`.

Layout: channels-last everywhere -- coordinates ``(B, N, 3)``, features ``(B, N, C)`` -- as
the VoteNet code of mtc is written (the reference CUDA ops take features as ``(B, C, N)``;
transpose once at the boundary if porting code that uses them).

Backends (argument ``backend`` of every op that computes indices):

* ``"torch"`` -- vectorised torch, runs on any device (the path CUDA tensors take);
* ``"numba"`` -- compiled CPU kernels (:mod:`mtc.ops._cpu_kernels`), CPU tensors only;
* ``"auto"`` (default) -- ``"numba"`` for CPU tensors, ``"torch"`` otherwise;
* ``"cuda_graph"`` -- furthest point sampling only, CUDA tensors only: the torch path captured once
  per shape and replayed as a CUDA graph (:mod:`mtc.ops.cuda_graphs`), the same kernels and indices
  at one launch per call instead of a few per step.

All give identical indices: they evaluate the reference's float expression
``dx * dx + dy * dy + dz * dz`` in the input dtype with IEEE rounding at every step. (nvcc
contracts that expression into fused multiply-adds by default, so the compiled CUDA reference
itself can differ in the last bit, and so decide differently on a distance exactly at a
threshold or an exact tie.) float16 / bfloat16 coordinates are computed in float32, as the
reference kernels are float32-only.
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Literal, Sequence

import numpy as np
import torch

from mtc.geometry import accepts_numpy

from ..checks import is_whole_number
from . import _cpu_kernels
from .cuda_graphs import furthest_point_sample_graph

Backend = Literal["auto", "torch", "numba"]
BACKENDS = ("auto", "torch", "numba")
FPSBackend = Literal["auto", "torch", "numba", "cuda_graph"]
FPS_BACKENDS = BACKENDS + ("cuda_graph",)

# Points per k-d leaf of the CPU sampler: the best of 32 / 64 / 128 / 256 in scripts/bench_ops.py.
_FPS_LEAF_SIZE = 128


# --------------------------------------------------------------------------------------------
# Shared checks (used by grouping and interpolate too)
# --------------------------------------------------------------------------------------------

def coordinate_limit(dtype: torch.dtype) -> float:
    """Largest coordinate magnitude whose squared distances cannot overflow ``dtype``'s compute type."""
    return float(np.sqrt(torch.finfo(torch.float64 if dtype == torch.float64 else torch.float32).max) / 4)


def check_coordinates(value, name: str, op: str) -> torch.Tensor:
    """A floating (B, N, 3) tensor of finite, in-range coordinates, or a ValueError naming it.

    In range: magnitudes up to ``coordinate_limit`` (4.6e18 for float32), so that every squared
    distance is finite and the spatial structures of the CPU kernels stay bounded.
    """
    if not isinstance(value, torch.Tensor):
        raise ValueError(f"{op}: {name} must be a torch tensor or numpy array, got {type(value).__name__}")
    if value.ndim != 3 or value.shape[-1] != 3:
        raise ValueError(f"{op}: {name} must have shape (B, N, 3), got {tuple(value.shape)}")
    if not value.is_floating_point():
        raise ValueError(f"{op}: {name} must be floating point, got {value.dtype}")
    if value.numel() == 0:
        return value
    largest = float(value.detach().abs().amax())  # NaN propagates, so one reduction checks both
    limit = coordinate_limit(value.dtype)
    if not largest <= limit:
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{op}: {name} contains NaN or infinite coordinates")
        raise ValueError(f"{op}: {name} has coordinates up to {largest:.3g} in magnitude; squared distances "
                         f"overflow beyond {limit:.3g}")
    return value


def check_same_batch(op: str, **tensors: torch.Tensor) -> None:
    """Equal batch sizes and one device across the named tensors, or a ValueError naming them."""
    names = list(tensors)
    first = tensors[names[0]]
    for name in names[1:]:
        other = tensors[name]
        if other.shape[0] != first.shape[0]:
            raise ValueError(f"{op}: {names[0]} and {name} have different batch sizes "
                             f"({first.shape[0]} and {other.shape[0]})")
        if other.device != first.device:
            raise ValueError(f"{op}: {names[0]} is on {first.device} but {name} on {other.device}")


def compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """The dtype the distances are evaluated in: the promoted input dtype, at least float32."""
    dtype = tensors[0].dtype
    for tensor in tensors[1:]:
        dtype = torch.promote_types(dtype, tensor.dtype)
    return dtype if dtype in (torch.float32, torch.float64) else torch.float32


def resolve_backend(backend: str, device: torch.device, op: str, choices: tuple[str, ...] = BACKENDS) -> str:
    """The backend ``backend`` means for tensors on ``device``; ValueError for unknown or impossible."""
    if backend not in choices:
        raise ValueError(f"{op}: backend must be one of {choices}, got {backend!r}")
    if backend == "auto":
        return "numba" if device.type == "cpu" else "torch"
    if backend == "numba" and device.type != "cpu":
        raise ValueError(f"{op}: backend 'numba' needs CPU tensors, got tensors on {device}")
    if backend == "cuda_graph" and device.type != "cuda":
        raise ValueError(f"{op}: backend 'cuda_graph' needs CUDA tensors, got tensors on {device}")
    return backend


def check_count(value, name: str, op: str, minimum: int) -> int:
    """A Python/numpy integer >= ``minimum`` (bools refused), or a ValueError naming it."""
    if not is_whole_number(value, minimum):
        raise ValueError(f"{op}: {name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def as_kernel_array(tensor: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    """A C-contiguous numpy view (or copy) of a CPU tensor in ``dtype``, for the numba kernels."""
    return tensor.detach().to(dtype).contiguous().numpy()


_POOL_LOCK = threading.Lock()
_POOLS: dict[tuple[int, int], ThreadPoolExecutor] = {}


def run_tasks(tasks: Sequence[Callable[[], object]]) -> None:
    """Run kernel calls (which release the GIL) on up to ``torch.get_num_threads()`` threads.

    The thread count follows torch's, so a data-loader worker that set
    ``torch.set_num_threads(1)`` stays single-threaded. Pools are per process: a forked child
    must not wait on threads that only exist in its parent. Errors re-raise in the caller.
    """
    workers = min(len(tasks), max(1, torch.get_num_threads()))
    if workers <= 1:
        for task in tasks:
            task()
        return
    key = (os.getpid(), workers)
    with _POOL_LOCK:
        pool = _POOLS.get(key)
        if pool is None:
            pool = _POOLS[key] = ThreadPoolExecutor(workers, thread_name_prefix="mtc-ops")
    for future in [pool.submit(task) for task in tasks]:
        future.result()


def chunk_ranges(length: int, parts: int) -> list[tuple[int, int]]:
    """``[start, stop)`` ranges splitting ``range(length)`` into at most ``parts`` near-equal chunks."""
    parts = max(1, min(parts, length))
    bounds = np.linspace(0, length, parts + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def tasks_per_cloud(batch: int) -> int:
    """Chunks per cloud: ~16 per thread in all, so that uneven clouds and centres still balance."""
    return max(1, -(-16 * max(1, torch.get_num_threads()) // max(1, batch)))


# --------------------------------------------------------------------------------------------
# Furthest point sampling
# --------------------------------------------------------------------------------------------

@accepts_numpy
def furthest_point_sample(xyz: torch.Tensor, num_samples: int, backend: FPSBackend = "auto") -> torch.Tensor:
    """Iterative furthest point sampling: (B, N, 3) -> (B, num_samples) int64 indices.

    Semantics of the reference CUDA kernel (VoteNet ``pointnet2`` / MMCV
    ``furthest_point_sample``): index 0 is picked first; every next pick is the point whose
    minimum squared distance to the picks so far is largest, that minimum starting at 1e10 as
    in the reference. Indices come in selection order. Once every distinct point is picked all
    minima are 0 and index 0 repeats, as in the reference.

    Ties: here the lowest index wins (``torch.argmax``'s rule). The CUDA kernel's differs. Each of
    its ``T`` threads (``T`` the largest power of two <= N, capped at 512 in VoteNet, 1024 in
    MMCV) keeps the lowest tied index ``k`` of its slot ``k % T``; the block reduction then has
    slot ``t`` absorb slot ``t + s`` for ``s = T/2, ..., 1``, keeping its own on a tie, so the
    slot whose bit-reversed number is lowest wins (slot 0, then the even slots before the odd
    ones). The two rules pick different points when tied points lie in different slots (N = 4,
    points 1 and 2 tied: the kernel picks 2, this function 1); they agree when every minimum is 0
    (both repeat index 0). Exact ties need exactly equal float distances (symmetric grids): a
    review found none on a 20k-point cloud quantised to 1 mm (2048 samples). VoteNet's kernel also
    skips points within ~3 cm of the origin (``mag <= 1e-3``); MMCV removed that and so does this
    function.

    ``num_samples`` may be 0 .. N. Not differentiable (indices).
    """
    op = "furthest_point_sample"
    check_coordinates(xyz, "xyz", op)
    num_samples = check_count(num_samples, "num_samples", op, 0)
    batch, n_points = xyz.shape[0], xyz.shape[1]
    if n_points == 0:
        raise ValueError(f"{op}: xyz has no points (shape {tuple(xyz.shape)})")
    if num_samples > n_points:
        raise ValueError(f"{op}: num_samples ({num_samples}) exceeds the number of points ({n_points})")
    dtype = compute_dtype(xyz)
    resolved = resolve_backend(backend, xyz.device, op, FPS_BACKENDS)
    if num_samples == 0 or batch == 0:
        return torch.zeros((batch, num_samples), dtype=torch.int64, device=xyz.device)
    if resolved == "numba":
        # one task per cloud: a cloud's steps are sequential by nature
        points = as_kernel_array(xyz, dtype)
        out = np.zeros((batch, num_samples), dtype=np.int64)
        run_tasks([functools.partial(_cpu_kernels.fps_cloud, points[b], _FPS_LEAF_SIZE, out[b])
                   for b in range(batch)])
        return torch.from_numpy(out)
    if resolved == "cuda_graph":
        return furthest_point_sample_graph(xyz.to(dtype), num_samples)
    with torch.no_grad():
        return _furthest_point_sample_torch(xyz.to(dtype), num_samples)


def _furthest_point_sample_torch(xyz: torch.Tensor, num_samples: int) -> torch.Tensor:
    """One step per sample over all clouds at once, keeping the running min-distance (B, N).

    A step is sequential by nature, so its cost is the number of ops it dispatches (a GPU launches
    each as a kernel) more than their arithmetic: every buffer is allocated once and each op writes
    into one. 7 ops a step, against 12 for the plain expression (the last pick's coordinates are
    gathered straight from the (3, B, N) layout the subtraction reads). Identical indices; on the
    2-core CPU 8 ops instead of 12 gave 1.18-1.34x a step at 512-2,048 points, 7 instead of 8 a further
    1.15-1.27x (1.05x at 20,000). The distance keeps the reference's ``(dx*dx + dy*dy) + dz*dz``.
    """
    batch, n_points, _ = xyz.shape
    device = xyz.device
    coords = xyz.permute(2, 0, 1).contiguous()  # (3, B, N): one subtraction covers x, y and z
    min_distance = torch.full((batch, n_points), _cpu_kernels.FPS_INITIAL_DISTANCE, dtype=xyz.dtype, device=device)
    picks = torch.zeros((num_samples, batch, 1), dtype=torch.int64, device=device)  # step-major: rows are contiguous
    picked = torch.empty((3, batch, 1), dtype=xyz.dtype, device=device)
    difference = torch.empty_like(coords)
    distance = torch.empty((batch, n_points), dtype=xyz.dtype, device=device)
    for j in range(1, num_samples):
        torch.gather(coords, 2, picks[j - 1].expand(3, batch, 1), out=picked)
        torch.sub(coords, picked, out=difference)
        difference.mul_(difference)
        torch.add(difference[0], difference[1], out=distance)
        distance.add_(difference[2])
        torch.minimum(min_distance, distance, out=min_distance)
        torch.argmax(min_distance, dim=1, keepdim=True, out=picks[j])  # first maximum: lowest index on ties
    return picks[..., 0].T.contiguous()

"""Furthest point sampling replayed as captured CUDA graphs (``backend="cuda_graph"``).

Why: a sampling step is a handful of tiny kernels over B x N values, and the paper VoteNet's
forward runs 4,096 such steps one after another, so on a GPU the host's launch cost can set the
time rather than the arithmetic. A CUDA graph records one call's kernels once and replays all of
them with one launch; the kernels, and so the indices, are those of the eager torch path.

Each (device, stream, dtype, batch, points, samples) gets its own graph, captured on first use
(that first call pays a warm-up, a capture and a device synchronisation) and kept in a small LRU
cache. A call copies its coordinates into the graph's input buffer, replays it on the current
stream and returns a copy of its output, so results never alias one another. Graphs are keyed on
the stream too: one graph's buffers must not be shared by work on two streams at once.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import torch

# Distinct sampling shapes of one training: five VoteNet calls x (training batch, a shorter last
# batch, the evaluation batch), with room for the Refiner's and a second model's.
MAX_GRAPHS = 32

_LOCK = threading.Lock()
_GRAPHS: "OrderedDict[tuple, _CapturedSampling]" = OrderedDict()


class _CapturedSampling:
    """One captured call of the torch sampling path: static input, graph, static output."""

    def __init__(self, xyz: torch.Tensor, num_samples: int):
        from .sampling import _furthest_point_sample_torch

        self.input = xyz.detach().clone()
        current = torch.cuda.current_stream(xyz.device)
        side = torch.cuda.Stream(device=xyz.device)
        side.wait_stream(current)
        # Warm up on a side stream, as torch.cuda.graphs asks, and capture on that same stream:
        # whatever a library creates lazily per stream then exists before the capture.
        with torch.cuda.stream(side):
            _furthest_point_sample_torch(self.input, num_samples)
        self.graph = torch.cuda.CUDAGraph()
        # thread_local: a data loader's pin-memory thread may call into CUDA during the capture
        with torch.cuda.graph(self.graph, stream=side, capture_error_mode="thread_local"):
            self.output = _furthest_point_sample_torch(self.input, num_samples)
        current.wait_stream(side)

    def __call__(self, xyz: torch.Tensor) -> torch.Tensor:
        self.input.copy_(xyz)
        self.graph.replay()
        return self.output.clone()


def furthest_point_sample_graph(xyz: torch.Tensor, num_samples: int) -> torch.Tensor:
    """The torch path's indices for CUDA ``xyz`` (B, N, 3) in float32/64, from a replayed graph.

    Reached through ``furthest_point_sample(..., backend="cuda_graph")``, which checks the input."""
    # The graph's buffers are ordinary tensors whatever mode the caller is in: inside Lightning's
    # validation (inference mode) a buffer made there could not be written by a later training call.
    with torch.inference_mode(False), torch.no_grad(), torch.autocast("cuda", enabled=False), \
            torch.cuda.device(xyz.device):
        stream = torch.cuda.current_stream(xyz.device)
        key = (xyz.device.index, stream.cuda_stream, xyz.dtype, *xyz.shape[:2], num_samples)
        with _LOCK:
            captured = _GRAPHS.get(key)
            if captured is None:
                captured = _GRAPHS[key] = _CapturedSampling(xyz, num_samples)
                if len(_GRAPHS) > MAX_GRAPHS:
                    _GRAPHS.popitem(last=False)
            else:
                _GRAPHS.move_to_end(key)
            return captured(xyz)


def clear_graphs() -> None:
    """Drop every captured graph (and the device memory it holds)."""
    with _LOCK:
        _GRAPHS.clear()

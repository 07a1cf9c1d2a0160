"""mtc.models.deterministic: the stand-ins for the CUDA kernels deterministic mode refuses.

They only run on a GPU in deterministic mode, so here each one is forced on CPU tensors (by making
``native_kernel_refused`` answer True) and compared with the native op it replaces: the same values
and the same input gradients, up to float rounding. The default path must stay the native one."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from mtc.models import deterministic


@pytest.fixture
def refused(monkeypatch):
    """Make every tensor look like a CUDA tensor in deterministic mode: the stand-ins run."""
    monkeypatch.setattr(deterministic, "native_kernel_refused", lambda tensor: True)


def value_and_grad(fn, inputs: torch.Tensor, *args, seed: int = 0):
    inputs = inputs.detach().requires_grad_(True)
    out = fn(inputs, *args)
    upstream = torch.randn(out.shape, dtype=out.dtype, generator=torch.Generator().manual_seed(seed))
    (grad,) = torch.autograd.grad(out, inputs, upstream)
    return out.detach(), grad


SIZES = [((5, 7), (20, 28)), ((1, 1), (9, 11)), ((10, 13), (4, 5)), ((7, 7), (7, 7)), ((3, 5), (10, 17)),
         ((38, 52), (152, 208))]


@pytest.mark.parametrize("dtype, tolerance", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
@pytest.mark.parametrize("in_hw, out_hw", SIZES)
def test_resize_bilinear_stand_in_equals_interpolate(monkeypatch, in_hw, out_hw, dtype, tolerance):
    x = torch.randn(2, 3, *in_hw, dtype=dtype, generator=torch.Generator().manual_seed(1))
    native = value_and_grad(lambda t: F.interpolate(t, size=out_hw, mode="bilinear", align_corners=False), x)
    monkeypatch.setattr(deterministic, "native_kernel_refused", lambda tensor: True)
    stand_in = value_and_grad(deterministic.resize_bilinear, x, out_hw)
    assert stand_in[0].shape == (2, 3, *out_hw)
    torch.testing.assert_close(stand_in[0], native[0], rtol=tolerance, atol=tolerance)
    torch.testing.assert_close(stand_in[1], native[1], rtol=tolerance, atol=tolerance)


def test_bilinear_weights_rows_sum_to_one():
    for in_size, out_size in [(1, 5), (5, 1), (7, 3), (3, 7), (152, 608)]:
        weights = deterministic.bilinear_weights(in_size, out_size, dtype=torch.float64)
        assert weights.shape == (out_size, in_size)
        torch.testing.assert_close(weights.sum(1), torch.ones(out_size, dtype=torch.float64))
        assert (weights >= 0).all()


def test_cross_entropy_stand_in_equals_the_mean_over_labelled_pixels(refused):
    generator = torch.Generator().manual_seed(2)
    logits = torch.randn(3, 11, 6, 8, dtype=torch.float64, generator=generator)
    target = torch.randint(0, 11, (3, 6, 8), generator=generator)
    target[0, :4] = 255
    target[2] = 255
    target[2, 0, 0] = 4
    native = value_and_grad(lambda t: F.cross_entropy(t, target, ignore_index=255), logits)
    stand_in = value_and_grad(deterministic.cross_entropy_mean, logits, target, 255)
    torch.testing.assert_close(stand_in[0], native[0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stand_in[1], native[1], rtol=1e-12, atol=1e-12)
    assert (stand_in[1][2].abs().sum((0,)) > 0).sum() == 1  # the ignored pixels get no gradient


def test_grid_sample_stand_in_equals_grid_sample_with_border_padding(refused):
    generator = torch.Generator().manual_seed(3)
    maps = torch.randn(2, 5, 9, 13, dtype=torch.float64, generator=generator)
    grid = torch.rand(2, 60, 1, 2, dtype=torch.float64, generator=generator) * 2.6 - 1.3  # some off the map
    grid[0, :4, 0] = torch.tensor([[1.0, 1.0], [-1.0, -1.0], [1 - 1 / 13, 1 - 1 / 9], [-1 + 1 / 13, 0.0]],
                                  dtype=torch.float64)  # the corners and the outermost cell centres
    native = value_and_grad(lambda m: F.grid_sample(m, grid, mode="bilinear", padding_mode="border",
                                                    align_corners=False), maps)
    stand_in = value_and_grad(deterministic.grid_sample_bilinear_border, maps, grid)
    assert stand_in[0].shape == (2, 5, 60, 1)
    torch.testing.assert_close(stand_in[0], native[0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(stand_in[1], native[1], rtol=1e-12, atol=1e-12)


def graph_nodes(out: torch.Tensor) -> set[str]:
    seen, todo = set(), [out.grad_fn]
    while todo:
        node = todo.pop()
        if node is not None and node.name() not in seen:
            seen.add(node.name())
            todo.extend(next_node for next_node, _ in node.next_functions)
    return seen


def test_the_native_ops_run_off_the_gpu_even_in_deterministic_mode():
    x = torch.randn(1, 2, 4, 4, requires_grad=True)
    try:
        torch.use_deterministic_algorithms(True)
        assert not deterministic.native_kernel_refused(x)  # a CPU tensor: PyTorch refuses nothing here
        assert "UpsampleBilinear2DBackward0" in graph_nodes(deterministic.resize_bilinear(x, (8, 8)))
        grid = torch.zeros(1, 3, 1, 2)
        assert "GridSampler2DBackward0" in graph_nodes(deterministic.grid_sample_bilinear_border(x, grid))
    finally:
        torch.use_deterministic_algorithms(False)


def test_the_stand_ins_run_only_where_a_backward_is_needed(refused):
    x = torch.randn(1, 2, 4, 4, requires_grad=True)
    assert "UpsampleBilinear2DBackward0" not in graph_nodes(deterministic.resize_bilinear(x, (8, 8)))
    calls = OpNames()
    with torch.no_grad(), calls:  # evaluation: the native forward repeats, so it is kept
        deterministic.resize_bilinear(x, (8, 8))
    assert "upsample_bilinear2d" in calls.names, calls.names


class OpNames(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.add(func.__name__.split(".")[0])
        return func(*args, **(kwargs or {}))

"""Stand-ins for the CUDA kernels that PyTorch's deterministic mode refuses, where the cascade needs them.

``trainer.deterministic=true`` makes Lightning call ``torch.use_deterministic_algorithms(True)``.
On a GPU, PyTorch then raises a RuntimeError for every kernel that has only a nondeterministic
(atomic-add) implementation. A training step of the cascades reaches three of them:

* the backward of bilinear ``F.interpolate`` (``upsample_bilinear2d_backward``): DeepLabV3+ resizes
  its ASPP output and both heads' logits that way;
* ``F.cross_entropy`` over images with the mean reduction (``nll_loss2d_forward``): the 2D loss of
  Eq. 3;
* the backward of ``F.grid_sample`` (``grid_sampler_2d_backward``): the Refiner reads the DL3 features
  bilinearly at its points (``refiner.fusion_train=dl3_features``).

Each function below computes the same thing with kernels that do repeat (matrix products, a plain sum,
``gather``) when that kernel would be refused: a CUDA tensor in deterministic mode (``warn_only``
too, whose native kernels would warn and still not repeat). Everywhere else it calls the native
op, so the default path and its numbers are untouched. The stand-ins equal the native ops up to
float rounding (``tests/test_deterministic_ops.py``).
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F


def native_kernel_refused(tensor: torch.Tensor) -> bool:
    """Whether deterministic mode rules out ``tensor``'s native kernel for the ops of this module."""
    return tensor.is_cuda and torch.are_deterministic_algorithms_enabled()


def _backward_refused(tensor: torch.Tensor) -> bool:
    """The resizing and sampling kernels repeat forwards; only their backward is refused."""
    return torch.is_grad_enabled() and tensor.requires_grad and native_kernel_refused(tensor)


def bilinear_weights(in_size: int, out_size: int, *, dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """(out_size, in_size) matrix of ``F.interpolate(mode="bilinear", align_corners=False)`` along one axis,
    from in_size to out_size (the source of output index i is ``(i + 0.5) * in / out - 0.5``, clamped at 0)."""
    return _bilinear_weights(in_size, out_size).to(dtype=dtype, device=device, copy=True)  # the cache stays intact


@lru_cache(maxsize=32)
def _shared_bilinear_weights(in_size: int, out_size: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """:func:`bilinear_weights` kept on the device, for the stand-in's matrix products, which only read it:
    a step resizes the same few shapes many times, and each copy would be a host-to-device transfer."""
    return bilinear_weights(in_size, out_size, dtype=dtype, device=device)


@lru_cache(maxsize=64)
def _bilinear_weights(in_size: int, out_size: int) -> torch.Tensor:
    scale = in_size / out_size
    source = ((torch.arange(out_size, dtype=torch.float64) + 0.5) * scale - 0.5).clamp_min(0.0)
    lower = source.floor().long().clamp_max(in_size - 1)
    upper = (lower + 1).clamp_max(in_size - 1)
    fraction = source - lower
    weights = torch.zeros(out_size, in_size, dtype=torch.float64)
    rows = torch.arange(out_size)
    weights.index_put_((rows, lower), 1.0 - fraction, accumulate=True)
    weights.index_put_((rows, upper), fraction, accumulate=True)
    return weights


def resize_bilinear(x: torch.Tensor, size: tuple[int, int] | torch.Size) -> torch.Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)`` of (B, C, h, w) ``x``; where deterministic
    mode refuses that backward, as two matrix products (rows, then columns), whose backward repeats."""
    if not _backward_refused(x):
        return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
    height, width = int(size[0]), int(size[1])
    rows = _shared_bilinear_weights(x.shape[-2], height, x.dtype, x.device)
    cols = _shared_bilinear_weights(x.shape[-1], width, x.dtype, x.device)
    return rows @ x @ cols.T


def cross_entropy_mean(logits: torch.Tensor, target: torch.Tensor, ignore_index: int) -> torch.Tensor:
    """``F.cross_entropy(logits, target, ignore_index=...)``, the mean over the pixels not ignored; where
    deterministic mode refuses the reduced image loss, the per-pixel losses summed and divided."""
    if not native_kernel_refused(logits):
        return F.cross_entropy(logits, target, ignore_index=ignore_index)
    per_pixel = F.cross_entropy(logits, target, ignore_index=ignore_index, reduction="none")  # 0 where ignored
    return per_pixel.sum() / (target != ignore_index).sum().to(per_pixel.dtype)


def grid_sample_bilinear_border(maps: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)``: (B, C, h, w)
    maps at (B, Ho, Wo, 2) normalised (x, y) -> (B, C, Ho, Wo). Where deterministic mode refuses that
    backward, the four neighbours are gathered and weighted (``gather``'s backward repeats)."""
    if not _backward_refused(maps):
        return F.grid_sample(maps, grid, mode="bilinear", padding_mode="border", align_corners=False)
    batch, channels, height, width = maps.shape
    out_hw = grid.shape[1:3]
    # Unnormalise as align_corners=False does, then hold the border (padding_mode="border").
    x = (((grid[..., 0] + 1) * width - 1) / 2).clamp(0, width - 1).flatten(1)   # (B, N)
    y = (((grid[..., 1] + 1) * height - 1) / 2).clamp(0, height - 1).flatten(1)
    x0, y0 = x.floor(), y.floor()
    wx, wy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp_max(width - 1), (y0 + 1).clamp_max(height - 1)  # weight 0 where clamped
    flat = maps.flatten(2)  # (B, C, h w)

    def corner(yy: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        return torch.gather(flat, 2, (yy * width + xx)[:, None, :].expand(-1, channels, -1))

    values = ((corner(y0, x0) * (1 - wx)[:, None] + corner(y0, x1) * wx[:, None]) * (1 - wy)[:, None]
              + (corner(y1, x0) * (1 - wx)[:, None] + corner(y1, x1) * wx[:, None]) * wy[:, None])
    return values.reshape(batch, channels, *out_hw)

"""Stack per-scene samples (:mod:`mtc.data.dataset`) into the batch of :mod:`mtc.data.batch`.

A sample carries its image as uint8 RGB plus the normalised depth channel; collate writes the
ImageNet-normalised RGB straight into the padded float batch (one pass over the pixels).

Images differ in size from scene to scene (and from epoch to epoch under random resizing), so
they pad to the batch's largest H and W, each rounded up to ``pad_multiple`` (32 by default: the
2D network's total stride), at the bottom and the right; ``image_valid`` marks the real pixels,
the image is zero and ``seg_gt`` ignore (255) in the padding. Padding only after the last row
and column keeps every pixel coordinate, so ``point_pixels`` and ``calib_K`` hold unchanged. GT
boxes pad to the batch's largest M with zero boxes, label -1 and ``gt_valid`` False.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch.utils.data import get_worker_info

from ..checks import whole_number
from . import batch as keys
from .classes import SEG_IGNORE
from .transforms import normalize_rgb_into

DEFAULT_PAD_MULTIPLE = 32
# A sample's image: uint8 RGB and the already normalised depth channel (see mtc.data.dataset).
SAMPLE_IMAGE_RGB = "image_rgb"
SAMPLE_IMAGE_DEPTH = "image_depth"
SAMPLE_KEYS = (keys.POINTS, keys.POINT_PIXELS, SAMPLE_IMAGE_RGB, SAMPLE_IMAGE_DEPTH, keys.IMAGE_SIZE, keys.SEG_GT,
               keys.GT_BOXES, keys.GT_LABELS, keys.CALIB_RTILT, keys.CALIB_K, keys.SCENE_ID)


def padded_size(size: int, multiple: int) -> int:
    return int(math.ceil(size / multiple) * multiple)


def _new_tensor(shape: tuple[int, ...], dtype: torch.dtype, fill: float | int | bool | None = None) -> torch.Tensor:
    """A batch tensor; inside a DataLoader worker it lives in shared memory from the start, as
    default_collate does it, so handing the batch to the main process copies nothing."""
    if get_worker_info() is None:
        out = torch.empty(shape, dtype=dtype)
    else:
        prototype = torch.empty(0, dtype=dtype)
        storage = prototype._typed_storage()._new_shared(math.prod(shape), device=prototype.device)
        out = prototype.new(storage).view(shape)
    return out if fill is None else out.fill_(fill)


def _stack(tensors: list[torch.Tensor], dtype: torch.dtype) -> torch.Tensor:
    out = _new_tensor((len(tensors), *tensors[0].shape), dtype)
    for i, tensor in enumerate(tensors):
        out[i] = tensor
    return out


def _check_samples(samples: Sequence[dict]) -> None:
    if len(samples) == 0:
        raise ValueError("cannot collate an empty list of samples")
    for sample in samples:
        missing = [k for k in SAMPLE_KEYS if k not in sample]
        if missing:
            raise ValueError(f"sample of scene {sample.get(keys.SCENE_ID, '?')} lacks the key(s) {missing}")
        rgb, depth, seg = sample[SAMPLE_IMAGE_RGB], sample[SAMPLE_IMAGE_DEPTH], sample[keys.SEG_GT]
        if rgb.ndim != 3 or rgb.shape[2] != 3 or tuple(depth.shape) != tuple(rgb.shape[:2]) \
                or tuple(seg.shape) != tuple(rgb.shape[:2]):
            raise ValueError(f"scene {sample[keys.SCENE_ID]}: image_rgb must be (H, W, 3) and image_depth and "
                             f"seg_gt (H, W), got {tuple(rgb.shape)}, {tuple(depth.shape)} and {tuple(seg.shape)}")
    first = samples[0]
    for sample in samples[1:]:
        for key in (keys.POINTS, keys.POINT_PIXELS):
            if sample[key].shape != first[key].shape:
                raise ValueError(f"{key} of scene {sample[keys.SCENE_ID]} is {tuple(sample[key].shape)} but of "
                                 f"scene {first[keys.SCENE_ID]} {tuple(first[key].shape)}: every sample of a batch "
                                 "needs the same number of points and painted channels")


def collate_scenes(samples: Sequence[dict], pad_multiple: int = DEFAULT_PAD_MULTIPLE) -> dict:
    """List of B samples -> one batch dict with exactly the keys, shapes and dtypes of mtc.data.batch."""
    whole_number(pad_multiple, "pad_multiple", 1)
    _check_samples(samples)
    count = len(samples)
    sizes = [tuple(s[SAMPLE_IMAGE_DEPTH].shape) for s in samples]
    height = padded_size(max(h for h, _ in sizes), pad_multiple)
    width = padded_size(max(w for _, w in sizes), pad_multiple)
    image = _new_tensor((count, 4, height, width), torch.float32, 0.0)
    image_valid = _new_tensor((count, height, width), torch.bool, False)
    seg_gt = _new_tensor((count, height, width), torch.int64, SEG_IGNORE)
    most_boxes = max(len(s[keys.GT_BOXES]) for s in samples)
    gt_boxes = _new_tensor((count, most_boxes, 7), torch.float32, 0.0)
    gt_labels = _new_tensor((count, most_boxes), torch.int64, -1)
    gt_valid = _new_tensor((count, most_boxes), torch.bool, False)
    for i, (sample, (h, w)) in enumerate(zip(samples, sizes)):
        normalize_rgb_into(image[i, :3, :h, :w], sample[SAMPLE_IMAGE_RGB])
        image[i, 3, :h, :w] = sample[SAMPLE_IMAGE_DEPTH]
        image_valid[i, :h, :w] = True
        seg_gt[i, :h, :w] = sample[keys.SEG_GT]
        boxes = sample[keys.GT_BOXES]
        gt_boxes[i, :len(boxes)] = boxes
        gt_labels[i, :len(boxes)] = sample[keys.GT_LABELS]
        gt_valid[i, :len(boxes)] = True
    return {
        keys.POINTS: _stack([s[keys.POINTS] for s in samples], torch.float32),
        keys.POINT_PIXELS: _stack([s[keys.POINT_PIXELS] for s in samples], torch.float32),
        keys.IMAGE: image,
        keys.IMAGE_VALID: image_valid,
        keys.IMAGE_SIZE: _stack([torch.as_tensor(s[keys.IMAGE_SIZE]) for s in samples], torch.int64),
        keys.SEG_GT: seg_gt,
        keys.GT_BOXES: gt_boxes,
        keys.GT_LABELS: gt_labels,
        keys.GT_VALID: gt_valid,
        keys.CALIB_RTILT: _stack([s[keys.CALIB_RTILT] for s in samples], torch.float32),
        keys.CALIB_K: _stack([s[keys.CALIB_K] for s in samples], torch.float32),
        keys.SCENE_ID: [str(s[keys.SCENE_ID]) for s in samples],
    }


class SceneCollator:
    """``collate_scenes`` with a fixed ``pad_multiple``, as a picklable DataLoader ``collate_fn``."""

    def __init__(self, pad_multiple: int = DEFAULT_PAD_MULTIPLE):
        whole_number(pad_multiple, "pad_multiple", 1)
        self.pad_multiple = pad_multiple

    def __call__(self, samples: Sequence[dict]) -> dict:
        return collate_scenes(samples, self.pad_multiple)

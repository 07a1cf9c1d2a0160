"""Per-scene pictures of the 2D segmentation predictions: RGB | GT | one panel per prediction | legend.

The building block of the qualitative figures (the paper's figure shows, per scene, RGB, the 1st 2D
prediction, the 1st 3D prediction, the 2nd 2D prediction, the 2nd 3D prediction and the GT); here
the 2D half, one panel per stage and head, checked against the GT mask.

Colours are those of :mod:`mtc.viz.draw` (``SEG_PALETTE``): background black, class ``k``
(segmentation label ``k + 1``) its tab10 colour, GT ignore pixels (255: overlaps, no depth) white
by default. Every panel is cropped to the scene's unpadded image (``image_size`` of the batch), so
the collate padding never shows. A prediction panel's title can carry the scene's mIoU, from
:mod:`mtc.evaluation.segmentation` (mean over the labels present in the GT or the prediction on
labelled pixels; 255 ignored).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from ..checks import whole_number
from ..data import batch as keys
from ..data.classes import NUM_SEG_CLASSES, SEG_IGNORE
from ..data.transforms import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB
from ..evaluation.segmentation import confusion_matrix, segmentation_iou
from ..models.segmenter import PROBABILITY_SOURCES, head_probabilities, segmentation_keys
from .draw import colorize_segmentation, draw_legend, hstack_panels, save_png

__all__ = ["ERROR_COLOUR", "HEAD_TITLES", "denormalize_rgb", "scene_miou", "prediction_title", "check_label_map",
           "labels_present", "argmax_labels",
           "segmentation_panels", "batch_segmentation_pictures", "write_segmentation_pictures"]

WHITE = (255, 255, 255)
# Wrongly labelled pixels with ``show_errors``: pure magenta is far from every tab10 class colour.
ERROR_COLOUR = (255, 0, 255)
HEAD_TITLES = {"dl3": "DL3", "aux": "Aux", "dl3+aux": "DL3+Aux"}
DEFAULT_HEADS = ("dl3", "aux", "dl3+aux")
LEGEND_WIDTH = 150


# -- the image -------------------------------------------------------------------------------
def denormalize_rgb(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """(4 or 3, H, W) network input -> (H, W, 3) uint8 RGB: the inverse of the data pipeline's normalisation.

    Inverts :func:`mtc.data.transforms.normalize_rgb_into` / :func:`~mtc.data.transforms.normalize_image`
    (``(rgb - IMAGENET_MEAN_RGB) / IMAGENET_STD_RGB``); channel 3 (depth), when there, is dropped.
    Values are rounded and clipped to [0, 255], so the photometric distortion's uint8 image comes
    back exactly. The batch's padding (zeros) comes back as the ImageNet mean colour, not black:
    crop to ``image_size``. (It belongs next to the forward normalisation in mtc.data.transforms.)
    """
    if isinstance(image, torch.Tensor):
        image = image.detach().cpu().numpy()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[0] not in (3, 4):
        raise ValueError(f"image must be a (4 or 3, H, W) normalised RGB(-D) image, got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"image must be a float (normalised) image, got dtype {image.dtype}")
    rgb = image[:3].astype(np.float64)
    if not np.isfinite(rgb).all():
        raise ValueError(f"image has {int((~np.isfinite(rgb)).sum())} non-finite RGB value(s)")
    mean = np.asarray(IMAGENET_MEAN_RGB, dtype=np.float64)[:, None, None]
    std = np.asarray(IMAGENET_STD_RGB, dtype=np.float64)[:, None, None]
    rgb = np.clip(np.rint(rgb * std + mean), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(rgb.transpose(1, 2, 0))


# -- per-scene mIoU and titles ---------------------------------------------------------------
def scene_miou(prediction: np.ndarray, gt: np.ndarray) -> float:
    """mIoU of one scene: mean IoU over the labels present in the GT or in the prediction on
    labelled pixels (255 skipped), by :mod:`mtc.evaluation.segmentation`; NaN without a labelled pixel."""
    confusion = confusion_matrix(np.asarray(prediction, dtype=np.int64), np.asarray(gt, dtype=np.int64))
    return segmentation_iou(confusion).miou


def prediction_title(name: str, miou: float | None) -> str:
    """A prediction panel's title: its name, and the scene's mIoU in percent when given."""
    if miou is None:
        return name
    if math.isnan(miou):
        return f"{name} (mIoU n/a)"
    return f"{name} (mIoU {100.0 * miou:.1f}%)"


# -- one scene -------------------------------------------------------------------------------
def check_label_map(name: str, labels, shape: tuple[int, int] | None, allow_ignore: bool) -> np.ndarray:
    """``labels`` as an (H, W) int64 map of segmentation labels (255 too with ``allow_ignore``);
    ValueError naming ``name`` for a wrong shape, dtype or label."""
    if isinstance(labels, torch.Tensor):
        labels = labels.detach().cpu().numpy()
    labels = np.asarray(labels)
    if labels.ndim != 2 or (shape is not None and labels.shape != shape):
        expected = f"{shape}" if shape is not None else "(H, W)"
        raise ValueError(f"{name} must be an {expected} label map (the RGB image's size), got shape {labels.shape}")
    if not (np.issubdtype(labels.dtype, np.integer) or labels.dtype == np.bool_):
        raise ValueError(f"{name} must be an integer label map, got dtype {labels.dtype}")
    labels = labels.astype(np.int64)
    bad = (labels < 0) | (labels >= NUM_SEG_CLASSES)
    if allow_ignore:
        bad &= labels != SEG_IGNORE
    if bad.any():
        allowed = f"[0, {NUM_SEG_CLASSES})" + (f" or {SEG_IGNORE} (ignore)" if allow_ignore else "")
        raise ValueError(f"{name} has labels outside {allowed}: {sorted(set(labels[bad].tolist()))[:5]}")
    return labels


def labels_present(labels: np.ndarray) -> set[int]:
    """The labels in [0, 11) that occur in an int64 label map (no 255)."""
    # A bincount over the 11 labels is ~10x quicker than np.unique on a whole image.
    return set(np.flatnonzero(np.bincount(labels.ravel(), minlength=NUM_SEG_CLASSES)).tolist())


# The names these helpers had before they became public.
_label_map, _labels_present = check_label_map, labels_present


def _crop_size(valid_hw, full_hw: tuple[int, int]) -> tuple[int, int]:
    if valid_hw is None:
        return full_hw
    try:
        height, width = (int(v) for v in (valid_hw.tolist() if hasattr(valid_hw, "tolist") else valid_hw))
    except (TypeError, ValueError) as error:
        raise ValueError(f"valid_hw must be a pair (H, W), got {valid_hw!r}") from error
    if not (1 <= height <= full_hw[0] and 1 <= width <= full_hw[1]):
        raise ValueError(f"valid_hw {(height, width)} must lie within the image's {full_hw}")
    return height, width


def _colour(name: str, value) -> np.ndarray:
    colour = np.asarray(value)
    integers = colour.shape == (3,) and np.issubdtype(colour.dtype, np.integer)
    if not (integers and ((colour >= 0) & (colour <= 255)).all()):
        raise ValueError(f"{name} must be three integers in [0, 255], got {value!r}")
    return colour.astype(np.uint8)


def segmentation_panels(rgb: np.ndarray, gt: np.ndarray, predictions: Mapping[str, np.ndarray],
                        valid_hw: tuple[int, int] | None = None, ignore_colour: tuple[int, int, int] = WHITE,
                        show_errors: bool = False, show_miou: bool = True, scene_id: str | None = None) -> np.ndarray:
    """One picture of a scene: RGB | GT mask | a panel per prediction | a legend of the labels present.

    Args:
        rgb: (H, W, 3) uint8 RGB (:func:`denormalize_rgb` of a batch image).
        gt: (H, W) integer labels, 0 background, 1..10 the classes, 255 ignore.
        predictions: title -> (H, W) predicted labels in [0, 11), in panel order (e.g.
            ``{"painter DL3": ..., "painter Aux": ...}``).
        valid_hw: the scene's unpadded (H, W): everything is cropped to it (None: no crop).
        ignore_colour: colour of the GT's ignore pixels (white, as the paper's figures).
        show_errors: draw every labelled pixel a prediction gets wrong in ``ERROR_COLOUR``.
        show_miou: put the scene's mIoU (:func:`scene_miou`) into each prediction's title.
        scene_id: named in the RGB panel's title.

    Returns:
        (24 + h, sum of panel widths + 4 px gaps, 3) uint8: ``hstack_panels`` of the cropped
        (h, w) panels and the 150 px legend, each under a 24 px title bar.
    """
    rgb = rgb.detach().cpu().numpy() if isinstance(rgb, torch.Tensor) else np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image (see denormalize_rgb), got {rgb.dtype} {rgb.shape}")
    full_hw = rgb.shape[:2]
    gt = _label_map("gt", gt, full_hw, allow_ignore=True)
    maps = {str(name): _label_map(f"prediction {name!r}", labels, full_hw, allow_ignore=False)
            for name, labels in predictions.items()}
    ignore_colour = _colour("ignore_colour", ignore_colour)
    height, width = _crop_size(valid_hw, full_hw)
    rgb, gt = rgb[:height, :width], gt[:height, :width]
    maps = {name: labels[:height, :width] for name, labels in maps.items()}

    gt_panel = colorize_segmentation(gt)
    gt_panel[gt == SEG_IGNORE] = ignore_colour
    panels, titles = [rgb, gt_panel], [f"scene {scene_id}: RGB" if scene_id is not None else "RGB",
                                       "GT" + (" (magenta: errors)" if show_errors else "")]
    present = _labels_present(gt[gt != SEG_IGNORE])
    for name, labels in maps.items():
        panel = colorize_segmentation(labels)
        if show_errors:
            panel[(gt != SEG_IGNORE) & (labels != gt)] = ERROR_COLOUR
        panels.append(panel)
        titles.append(prediction_title(name, scene_miou(labels, gt) if show_miou else None))
        present |= _labels_present(labels)
    panels.append(draw_legend(height, sorted(present), width=LEGEND_WIDTH, ignore_colour=ignore_colour))
    titles.append("legend")
    return hstack_panels(panels, titles)


# -- output batches --------------------------------------------------------------------------
def _check_batch(batch: Mapping, stage_names: Sequence[str], heads: Sequence[str]) -> None:
    required = [keys.IMAGE, keys.SEG_GT, keys.IMAGE_SIZE, keys.SCENE_ID]
    for stage in stage_names:
        stage_keys = segmentation_keys(stage)
        required += [stage_keys.dl3_logits, stage_keys.aux_logits]
    for key in required:
        if key not in batch:
            raise ValueError(f"batch lacks the key {key!r} (is the stage run and its output merged in?); "
                             f"keys present: {sorted(batch)}")
    unknown = [head for head in heads if head not in PROBABILITY_SOURCES]
    if unknown:
        raise ValueError(f"unknown segmentation head(s) {unknown}: choose from {PROBABILITY_SOURCES}")
    gt_shape = tuple(batch[keys.SEG_GT].shape)
    for stage in stage_names:
        for key in segmentation_keys(stage)[:2]:
            shape = tuple(batch[key].shape)
            if len(shape) != 4 or (shape[0],) + shape[2:] != gt_shape:
                raise ValueError(f"batch[{key!r}] must be (B, C, H, W) logits over seg_gt's (B, H, W) = {gt_shape}, "
                                 f"got {shape}")
    if len(batch[keys.SCENE_ID]) != gt_shape[0]:
        raise ValueError(f"batch has {len(batch[keys.SCENE_ID])} scene ids for {gt_shape[0]} scenes")


def argmax_labels(probabilities: torch.Tensor) -> np.ndarray:
    """(C, H, W) -> (H, W) int64 index of the largest value (the first on ties, as ``argmax(0)``)."""
    # torch's CPU argmax over a strided channel axis is ~4x slower than over the innermost one
    # (0.16 s vs 0.04 s at 530 x 730, 2-core CPU), so the channels go last first.
    return probabilities.permute(1, 2, 0).contiguous().argmax(-1).cpu().numpy()


_argmax_labels = argmax_labels  # its name before it became public


@torch.no_grad()
def batch_segmentation_pictures(batch: Mapping, stage_names: Sequence[str], heads: Sequence[str] = DEFAULT_HEADS,
                                max_scenes: int | None = None, **panel_options) -> list[tuple[str, np.ndarray]]:
    """``(scene_id, picture)`` per scene of an output batch (the data batch with the 2D stages' logits).

    The predictions are the argmax of :func:`mtc.models.segmenter.head_probabilities` for every
    stage of ``stage_names`` and head of ``heads`` (``dl3``, ``aux``, ``dl3+aux``), titled e.g.
    ``"painter DL3"``; each scene is cropped to its ``image_size``. ``max_scenes`` renders only
    the first scenes; ``panel_options`` go to :func:`segmentation_panels` (``show_errors``, ...).
    """
    stage_names, heads = list(stage_names), list(heads)
    _check_batch(batch, stage_names, heads)
    count = len(batch[keys.SCENE_ID]) if max_scenes is None else min(max_scenes, len(batch[keys.SCENE_ID]))
    pictures = []
    for index in range(count):
        height, width = (int(v) for v in batch[keys.IMAGE_SIZE][index].tolist())
        # Crop first: the padding's argmax is not shown, so it need not be computed.
        crop = (slice(None), slice(None, height), slice(None, width))
        predictions = {}
        for stage in stage_names:
            stage_keys = segmentation_keys(stage)
            dl3 = batch[stage_keys.dl3_logits][index][crop].detach()
            aux = batch[stage_keys.aux_logits][index][crop].detach()
            for head in heads:
                probabilities = head_probabilities(dl3[None], aux[None], head)[0]
                predictions[f"{stage} {HEAD_TITLES[head]}"] = _argmax_labels(probabilities)
        scene_id = str(batch[keys.SCENE_ID][index])
        rgb = denormalize_rgb(batch[keys.IMAGE][index][:, :height, :width])
        gt = batch[keys.SEG_GT][index][:height, :width]
        pictures.append((scene_id, segmentation_panels(rgb, gt, predictions, scene_id=scene_id, **panel_options)))
    return pictures


def write_segmentation_pictures(batches: Iterable[Mapping], stage_names: Sequence[str], out_dir: str | Path,
                                max_scenes: int = 8, heads: Sequence[str] = DEFAULT_HEADS,
                                **panel_options) -> list[Path]:
    """Write ``<out_dir>/<scene_id>_seg.png`` (atomically) for the first ``max_scenes`` scenes of ``batches``.

    Batches are drawn from the iterable only until ``max_scenes`` scenes are written. A scene id
    met twice is written twice (the later picture wins). Returns the written paths in order.
    """
    whole_number(max_scenes, "max_scenes", 0)
    out_dir = Path(out_dir)
    written: list[Path] = []
    if max_scenes == 0:
        return written
    for batch in batches:
        for scene_id in batch.get(keys.SCENE_ID, [])[:max_scenes - len(written)]:
            if Path(str(scene_id)).name != str(scene_id) or str(scene_id) in ("", ".", ".."):
                raise ValueError(f"scene id {scene_id!r} is not a plain file name; cannot name its picture")
        for scene_id, picture in batch_segmentation_pictures(batch, stage_names, heads,
                                                             max_scenes=max_scenes - len(written), **panel_options):
            written.append(save_png(out_dir / f"{scene_id}_seg.png", picture))
        if len(written) >= max_scenes:
            break
    return written

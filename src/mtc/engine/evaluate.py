"""The evaluation protocol: run a cascade over the validation split K times with different point-sampling
seeds (the paper uses 5) and report mean +- std of every metric.

One pass gives a flat ``{metric: value}``: the 3D detection figures of the cascade's final boxes
(``mAP``, ``AP@0.25``, ``AP/<class>@0.25``, ... -- :meth:`DetectionResult.to_flat_dict`) when it
has a 3D stage, and for every 2D stage and head ``<stage>/<head>/mIoU``, ``<stage>/<head>/IoU/<label>``
(heads ``dl3``, ``aux`` and their ensemble ``dl3+aux``), on the generated 2D ground truth.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..evaluation import evaluate_detections
from ..models.detector import ground_truth_per_scene
from ..models.segmenter import SegmentationStage


def move_batch(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def segmentation_stages(model) -> dict[str, SegmentationStage]:
    return {name: stage for name, stage in model.stages.items() if isinstance(stage, SegmentationStage)}


@torch.no_grad()
def evaluate_once(model, datamodule, seed: int, device: torch.device, split: str = "val",
                  iou_thresholds: Sequence[float] | None = None) -> dict[str, float]:
    """Every metric of one pass over ``split`` with point-sampling ``seed``, as a flat dict."""
    model.eval()
    datamodule.set_sampling_seed(seed)
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    segmenters = segmentation_stages(model)
    for stage in segmenters.values():  # each 2D stage measures its heads with its own validation metrics
        stage.reset_metrics("val")
    predictions, ground_truth = [], []
    for batch in loader:
        outputs = model(move_batch(batch, device))
        if model.makes_detections:
            predictions += model.detections(outputs)
            ground_truth += ground_truth_per_scene(outputs)
        for stage in segmenters.values():
            stage.update_metrics(outputs, "val")
    flat: dict[str, float] = {}
    if model.makes_detections:
        kwargs = {} if iou_thresholds is None else {"iou_thresholds": tuple(iou_thresholds)}
        flat.update(evaluate_detections(predictions, ground_truth, list(model.class_names), **kwargs).to_flat_dict())
    for name, stage in segmenters.items():
        stage.compute_metrics("val")
        flat.update({f"{name}/{source}/{key}": value for source, values in stage.last_validation.items()
                     for key, value in values.items()})
    return flat


def evaluate_model(model, datamodule, seeds: Sequence[int], device: torch.device, split: str = "val",
                   iou_thresholds: Sequence[float] | None = None):
    """The paper's protocol: one evaluation per point-sampling seed, then mean ± std of every metric."""
    from ..evaluation import evaluate_repeated

    datamodule.setup("validate")
    model = model.to(device)
    return evaluate_repeated(lambda seed: evaluate_once(model, datamodule, seed, device, split, iou_thresholds),
                             seeds=tuple(seeds))


def headline(model, result) -> tuple[str, float] | None:
    """(name, mean) of the figure a sweep optimises: 3D mAP, or the last 2D stage's mIoU."""
    if model.makes_detections:
        return "mAP", result.mean["mAP"]
    segmenters = segmentation_stages(model)
    if not segmenters:
        return None
    name, stage = list(segmenters.items())[-1]
    key = f"{name}/{stage.output_head}/mIoU"
    return key, result.mean[key]


@torch.no_grad()
def write_pictures(model, datamodule, folder, num_scenes: int, device: torch.device, seed: int = 0) -> list:
    """The first ``num_scenes`` validation scenes as pictures of every 2D stage's heads next to the GT
    (``<folder>/<scene>_seg.png``, :mod:`mtc.viz.segmentation`); nothing for a cascade without 2D stages."""
    from ..viz.segmentation import write_segmentation_pictures

    stages = list(segmentation_stages(model))
    if not stages or num_scenes <= 0:
        return []
    model.eval()
    datamodule.setup("validate")
    datamodule.set_sampling_seed(seed)
    outputs = (model(move_batch(batch, device)) for batch in datamodule.val_dataloader())
    return write_segmentation_pictures(outputs, stages, folder, max_scenes=num_scenes)

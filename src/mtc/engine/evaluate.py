"""The evaluation protocol: run a model over the validation split K times with different point-sampling
seeds (the paper uses 5) and report mean +- std of every metric."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..data.classes import CLASS_NAMES
from ..evaluation import evaluate_detections
from ..models.proposer import ground_truth_per_scene


def move_batch(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


@torch.no_grad()
def collect_detections(model, loader, device: torch.device) -> tuple[list[dict], list[dict]]:
    """Every scene's detections and GT boxes from one pass over ``loader``."""
    model.eval()
    predictions, ground_truth = [], []
    for batch in loader:
        batch = move_batch(batch, device)
        outputs = model(batch)
        predictions += model.detections(batch, outputs)
        ground_truth += ground_truth_per_scene(batch)
    return predictions, ground_truth


def evaluate_once(model, datamodule, seed: int, device: torch.device, split: str = "val",
                  iou_thresholds: Sequence[float] | None = None, class_names: Sequence[str] = CLASS_NAMES):
    """The full :class:`~mtc.evaluation.detection.DetectionResult` of one pass with ``seed``."""
    datamodule.set_sampling_seed(seed)
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    predictions, ground_truth = collect_detections(model, loader, device)
    kwargs = {} if iou_thresholds is None else {"iou_thresholds": tuple(iou_thresholds)}
    return evaluate_detections(predictions, ground_truth, list(class_names), **kwargs)


def evaluate_model(model, datamodule, seeds: Sequence[int], device: torch.device, split: str = "val",
                   iou_thresholds: Sequence[float] | None = None):
    """The paper's protocol: one evaluation per point-sampling seed, then mean ± std of every metric."""
    from ..evaluation import evaluate_repeated

    datamodule.setup("validate")
    model = model.to(device)

    def once(seed: int) -> dict[str, float]:
        return evaluate_once(model, datamodule, seed, device, split, iou_thresholds,
                             getattr(model, "class_names", CLASS_NAMES)).to_flat_dict()

    return evaluate_repeated(once, seeds=tuple(seeds))

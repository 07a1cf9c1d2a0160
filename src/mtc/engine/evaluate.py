"""The evaluation protocol: run a cascade over the validation split K times with different point-sampling
seeds (the paper uses 5) and report mean +- std of every metric.

One pass gives a flat ``{metric: value}``: the 3D detection figures of the cascade's final boxes
(``mAP``, ``AP@0.25``, ``AP@0.25/<class>``, ... -- :meth:`DetectionResult.to_flat_dict`) when it
has a 3D stage, and for every 2D stage and head ``<stage>/<head>/mIoU``, ``<stage>/<head>/IoU/<label>``
(heads ``dl3``, ``aux`` and their ensemble ``dl3+aux``), on the generated 2D ground truth.
:func:`evaluate_model` also keeps three things of its first pass (:class:`EvaluatedResult`): the
precision-recall curves, which the report writes to ``pr_curves.npz`` / ``pr_curves.png``, each 3D
stage's best-F1 operating point, which the figures draw its boxes from (:mod:`mtc.engine.figures`), and
every 3D stage's boxes of every scene, which the report writes to ``detections.npz``
(:mod:`mtc.evaluation.saved_detections`).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from ..checks import is_whole_number, whole_number
from ..data.batch import SCENE_ID
from ..evaluation import RepeatedResult, evaluate_detections
from ..evaluation.detection import EvaluationInputError, PRCurve, check_iou_thresholds
from ..evaluation.operating_point import OPERATING_POINT_IOU, OperatingPoint, best_f1_operating_point
from ..models.detector import DetectionStage, ground_truth_per_scene
from ..models.segmenter import SegmentationStage


# Where a run keeps its evaluation of the training split (``evaluation/<this>/``, ``eval.train_split``).
TRAIN_SPLIT_EVALUATION = "train_split"


def check_seeds(seeds, key: str = "eval.seeds") -> list[int]:
    """The point-sampling seeds of an evaluation: one non-negative integer or a non-empty list of
    distinct ones (a repeated seed repeats its pass and shrinks the std); ValueError naming ``key``."""
    values = list(seeds) if isinstance(seeds, Sequence) and not isinstance(seeds, str) else [seeds]
    if (not values or not all(is_whole_number(s, 0) for s in values)
            or len(set(values)) != len(values)):
        raise ValueError(f"{key} must be a non-negative integer or a non-empty list of distinct ones, e.g. "
                         f"{key}=[0,1,2], got {seeds!r}")
    return values


def check_count(value, key: str) -> int:
    """A number of scenes to draw (``eval.pictures``, ``viz.num_scenes``): an integer >= 0."""
    return whole_number(value, key, minimum=0)


def check_score_threshold(value, key: str = "viz.score_threshold") -> float | None:
    """The figures' score threshold: a number in [0, 1], or None (each 3D stage's best-F1 score)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{key} must be a number in [0, 1] or null (each 3D stage's best F1), got {value!r}")
    return float(value)


def check_evaluation_settings(cfg) -> None:
    """A run's ``eval.*`` and ``viz.*`` values, checked before it trains: the evaluation and the
    figures come after the fit, which must not run for hours to stop at a seed or a count that could
    have been refused at once (the stages' validation reads ``eval.iou_thresholds`` too). ValueError
    naming the key."""
    evaluation, viz = cfg.get("eval") or {}, cfg.get("viz") or {}
    if cfg.get("evaluate", True):
        check_seeds(evaluation.get("seeds"))
    if evaluation.get("iou_thresholds") is not None:
        try:
            check_iou_thresholds(evaluation.get("iou_thresholds"))
        except EvaluationInputError as error:
            raise ValueError(f"eval.{error}") from error
    check_count(evaluation.get("pictures", 0), "eval.pictures")
    check_count(viz.get("num_scenes", 0), "viz.num_scenes")
    check_score_threshold(viz.get("score_threshold"))


def move_batch(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def segmentation_stages(model) -> dict[str, SegmentationStage]:
    return {name: stage for name, stage in model.stages.items() if isinstance(stage, SegmentationStage)}


@dataclass(frozen=True)
class PassDetections:
    """One pass's boxes: per 3D stage in cascade order (the cascade's own last) one entry per scene,
    the ground truth, and the scenes' ids -- what ``detections.npz`` holds
    (:mod:`mtc.evaluation.saved_detections`)."""

    scene_ids: tuple[str, ...]
    stages: Mapping[str, list]
    ground_truth: list
    seed: int
    split: str


@dataclass(frozen=True)
class EvaluatedResult(RepeatedResult):
    """A :class:`RepeatedResult` plus, of the pass with ``curve_seed``, the precision-recall curves
    (``{(threshold key, class): PRCurve}``), every 3D stage's best-F1 operating point at IoU 0.25
    (``{stage: OperatingPoint or None}``, None: no true positive) and, where kept, every 3D stage's
    boxes (:class:`PassDetections`); all None for a cascade without 3D output."""

    curves: Mapping[tuple[str, str], PRCurve] | None = field(default=None, compare=False, repr=False)
    class_names: tuple[str, ...] = ()
    curve_seed: int | None = None
    operating_points: Mapping[str, OperatingPoint | None] | None = field(default=None, compare=False, repr=False)
    detections: PassDetections | None = field(default=None, compare=False, repr=False)


def best_f1_per_stage(detections: Mapping[str, list], ground_truth: list, class_names: Sequence[str],
                      iou_threshold: float = OPERATING_POINT_IOU) -> dict[str, OperatingPoint | None]:
    """Per 3D stage, the best-F1 operating point of its detections (``{stage: one entry per scene}``)."""
    return {name: best_f1_operating_point(scenes, ground_truth, list(class_names), iou_threshold)
            for name, scenes in detections.items()}


def stage_detections(model, outputs: dict) -> dict[str, list]:
    """Per 3D stage (cascade order), its detections of every scene of an output batch; the last 3D
    stage's are the cascade's own (:meth:`CascadeModule.detections`: with recursion, of every pass)."""
    detectors = [name for name, stage in model.stages.items() if isinstance(stage, DetectionStage)]
    return {name: (model.detections(outputs) if name == detectors[-1] else model.stages[name].detections(outputs))
            for name in detectors}


def evaluation_loader(datamodule, split: str = "val"):
    """The batches an evaluation of ``split`` reads: mtc's DataModules give any split
    (``evaluation_dataloader``: val, test or train); another DataModule (any object with Lightning's
    loader methods) its ``val_dataloader`` / ``test_dataloader``."""
    if hasattr(datamodule, "evaluation_dataloader"):
        return datamodule.evaluation_dataloader(split)
    if split in ("val", "test") and hasattr(datamodule, f"{split}_dataloader"):
        return getattr(datamodule, f"{split}_dataloader")()
    raise ValueError(f"{type(datamodule).__name__} has no evaluation_dataloader nor {split}_dataloader: it cannot "
                     f"evaluate the {split!r} split")


@torch.no_grad()
def evaluate_once(model, datamodule, seed: int, device: torch.device, split: str = "val",
                  iou_thresholds: Sequence[float] | None = None, curves: list | None = None,
                  operating_points: list | None = None, detections: list | None = None) -> dict[str, float]:
    """Every metric of one pass over ``split`` with point-sampling ``seed``, as a flat dict. With a
    ``curves`` list, the pass's precision-recall curves are appended to it; with an ``operating_points``
    list, each 3D stage's best-F1 operating point (``{stage: OperatingPoint or None}``; 3D cascades);
    with a ``detections`` list, the pass's :class:`PassDetections` (3D cascades)."""
    model.eval()
    datamodule.set_sampling_seed(seed)
    loader = evaluation_loader(datamodule, split)
    segmenters = segmentation_stages(model)
    for stage in segmenters.values():  # each 2D stage measures its heads with its own validation metrics
        stage.reset_metrics("val")
    keep_stages = operating_points is not None or detections is not None
    predictions, ground_truth, scene_ids = [], [], []
    every_stage: dict[str, list] = {}   # with keep_stages: each 3D stage's detections
    for batch in loader:
        outputs = model(move_batch(batch, device))
        if model.makes_detections:
            if not keep_stages:
                predictions += model.detections(outputs)
            else:
                for name, boxes in stage_detections(model, outputs).items():
                    every_stage.setdefault(name, []).extend(boxes)
            ground_truth += ground_truth_per_scene(outputs)
            scene_ids += [str(scene) for scene in outputs[SCENE_ID]]
        for stage in segmenters.values():
            stage.update_metrics(outputs, "val")
    flat: dict[str, float] = {}
    if model.makes_detections:
        if keep_stages:
            predictions = list(every_stage.values())[-1] if every_stage else []
        if operating_points is not None:
            operating_points.append(best_f1_per_stage(every_stage, ground_truth, model.class_names))
        if detections is not None:
            detections.append(PassDetections(tuple(scene_ids), every_stage, ground_truth, seed, split))
        kwargs = {} if iou_thresholds is None else {"iou_thresholds": tuple(iou_thresholds)}
        result = evaluate_detections(predictions, ground_truth, list(model.class_names),
                                     return_curves=curves is not None, scene_order=scene_ids, **kwargs)
        flat.update(result.to_flat_dict())
        if curves is not None:
            curves.append(result.curves)
    for name, stage in segmenters.items():
        stage.compute_metrics("val")
        flat.update({f"{name}/{source}/{key}": value for source, values in stage.last_validation.items()
                     for key, value in values.items()})
    return flat


def depends_on_point_sampling(model) -> bool:
    """False for a cascade of the Painter alone: images in, images out, the points never read -- its
    passes over the seeds would be identical."""
    from ..models.painter import Painter

    return not all(isinstance(stage, Painter) for stage in model.stages.values())


def evaluate_model(model, datamodule, seeds: Sequence[int], device: torch.device, split: str = "val",
                   iou_thresholds: Sequence[float] | None = None, keep_detections: bool = True) -> EvaluatedResult:
    """The paper's protocol: one evaluation per point-sampling seed, then mean ± std of every metric;
    the precision-recall curves, the operating points and (``keep_detections``) the boxes are those of
    the first seed's pass. A cascade that never reads the points (the Painter alone) is evaluated
    once, with the first seed."""
    from ..evaluation import evaluate_repeated

    datamodule.setup("validate")
    model = model.to(device)
    seeds = tuple(seeds) if depends_on_point_sampling(model) else tuple(seeds)[:1]
    curves: list = []
    points: list = []
    boxes: list = []

    def evaluate(seed: int) -> dict[str, float]:
        first = bool(seeds) and seed == seeds[0]
        return evaluate_once(model, datamodule, seed, device, split, iou_thresholds, curves=curves if first else None,
                             operating_points=points if first else None,
                             detections=boxes if first and keep_detections else None)

    result = evaluate_repeated(evaluate, seeds=seeds)
    return EvaluatedResult(seeds=result.seeds, runs=result.runs, mean=result.mean, std=result.std, ddof=result.ddof,
                           curves=curves[0] if curves else None, class_names=tuple(model.class_names),
                           curve_seed=seeds[0] if curves else None, operating_points=points[0] if points else None,
                           detections=boxes[0] if boxes else None)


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
    return write_segmentation_pictures(validation_outputs(model, datamodule, device, seed), stages, folder,
                                       max_scenes=num_scenes)


def validation_outputs(model, datamodule, device: torch.device, seed: int = 0) -> Iterator[dict]:
    """The cascade's output batch dictionaries over the validation split, in order, point sampling
    seeded by ``seed`` -- what the pictures and figures draw (run it under ``torch.no_grad``)."""
    model.eval().to(device)
    datamodule.setup("validate")
    datamodule.set_sampling_seed(seed)
    for batch in datamodule.val_dataloader():
        yield model(move_batch(batch, device))

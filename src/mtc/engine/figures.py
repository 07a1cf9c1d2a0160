"""The qualitative figures (the paper's Fig. 4): run a cascade on the first validation scenes and draw them.

Per scene, in ``folder``:

* ``<scene>_cascade.png`` -- every stage's prediction in cascade order, then the GT
  (:mod:`mtc.viz.cascade_figure`). A 2D stage shows the argmax of its class probabilities from its
  ``output_head`` (what it hands on); a 3D stage its post-processed detections, the last one the
  cascade's own (:meth:`CascadeModule.detections`, with recursion the ensemble of every pass; the
  other panels then show the last pass).
* ``<scene>.ply`` -- the scene's points coloured by the final detections, with their wireframes
  (:mod:`mtc.viz.ply`).
* ``operating_points.json`` -- with ``score_threshold=None`` (the default, ``viz.score_threshold:
  null``), the threshold each 3D stage's boxes are drawn from: its best-F1 operating point over the
  validation split at IoU > 0.25 (:mod:`mtc.evaluation.operating_point`), so that a stage whose
  scores are calibrated lower (the Refiner's IoU estimate) is not drawn empty. A stage without any
  true positive falls back to :data:`DEFAULT_SCORE_THRESHOLD` (``"score": null`` in the file).

A painted cascade (``cascade.painter: true``, ``2d3d2d3d``) reads its first 2D prediction from points
painted by a Painter that is not one of its stages; give that Painter (:func:`cascade_painter` loads it
from ``painter.ckpt``) and its prediction on the image becomes the first panel. (The cache it painted
was computed at the scene's native size, the panel at the evaluation size: the same network, but not
bit for bit the probabilities on the points.)
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from ..data import batch as keys
from ..evaluation import atomic_write_text
from ..evaluation.operating_point import OPERATING_POINT_IOU, OperatingPoint
from ..models.detector import DetectionStage, ground_truth_per_scene
from ..models.segmenter import SegmentationStage
from ..viz.cascade_figure import (DEFAULT_SCORE_THRESHOLD, DetectionPrediction, SegmentationPrediction,
                                  confident_detections, scene_figure, threshold_of)
from ..viz.draw import save_png
from ..viz.ply import DEFAULT_EDGE_STEP, ply_writer_missing, write_scene_ply
from ..viz.segmentation import argmax_labels
from .evaluate import best_f1_per_stage, check_count, check_score_threshold, stage_detections, validation_outputs

log = logging.getLogger(__name__)

__all__ = ["cascade_painter", "figure_writer_problem", "stage_operating_points", "stage_predictions",
           "write_cascade_figures"]


def cascade_painter(cfg: DictConfig | dict):
    """The Painter whose paint a painted cascade reads (``painter.ckpt`` of its configuration), or None:
    for a cascade that is not painted, or whose Painter checkpoint is gone (logged, naming the file)."""
    from .checkpoint import CheckpointError, load_model
    from .paint import find_painter

    cascade = cfg.get("cascade") or {}
    checkpoint = (cfg.get("painter") or {}).get("ckpt")
    if not cascade.get("painter", False) or checkpoint is None:
        return None
    try:
        model, _ = load_model(checkpoint)
        return find_painter(model)
    except (CheckpointError, ValueError) as error:
        log.warning("figures without the 1st 2D panel: cannot load the Painter from %s (%s)", checkpoint, error)
        return None


def _scene_labels(probabilities: torch.Tensor, image_size: torch.Tensor) -> list:
    """Per scene, the (h, w) argmax labels of (B, C, H, W) probabilities inside its unpadded image."""
    labels = []
    for scene, (height, width) in zip(probabilities, image_size.tolist()):
        labels.append(argmax_labels(scene[:, :height, :width]))
    return labels


@torch.no_grad()
def stage_operating_points(model, datamodule, device: torch.device | str, seed: int = 0,
                           iou_threshold: float = OPERATING_POINT_IOU) -> dict[str, OperatingPoint | None]:
    """Per 3D stage, the best-F1 operating point of its detections over the validation split (point
    sampling seeded by ``seed``); None for a stage without any true positive."""
    predictions: dict[str, list] = {}
    ground_truth: list = []
    for outputs in validation_outputs(model, datamodule, torch.device(device), seed):
        for name, detections in stage_detections(model, outputs).items():
            predictions.setdefault(name, []).extend(detections)
        ground_truth += ground_truth_per_scene(outputs)
    return best_f1_per_stage(predictions, ground_truth, model.class_names, iou_threshold)


def stage_predictions(model, outputs: dict, painter=None) -> list[list]:
    """Per scene of an output batch, the predictions of the figure's panels in cascade order
    (:class:`SegmentationPrediction` / :class:`DetectionPrediction`); ``painter``'s comes first."""
    per_scene: list[list] = [[] for _ in outputs[keys.SCENE_ID]]
    image_size = outputs[keys.IMAGE_SIZE].cpu()
    ordered = ([(painter.NAME, painter)] if painter is not None else []) + list(model.stages.items())
    detections = stage_detections(model, outputs)
    for name, stage in ordered:
        if isinstance(stage, SegmentationStage):
            # The Painter is not a stage of the cascade: its logits are not in the outputs yet.
            source = {**outputs, **stage(outputs)} if stage is painter else outputs
            labels = _scene_labels(stage.probabilities(source, stage.output_head), image_size)
            for scene, scene_labels in zip(per_scene, labels):
                scene.append(SegmentationPrediction(name, scene_labels, stage.output_head))
        elif isinstance(stage, DetectionStage):
            for scene, scene_detections in zip(per_scene, detections[name]):
                scene.append(DetectionPrediction.from_detections(name, scene_detections))
    return per_scene


def _file_stem(scene_id) -> str:
    stem = str(scene_id)
    if Path(stem).name != stem or stem in ("", ".", ".."):
        raise ValueError(f"scene id {scene_id!r} is not a plain file name; cannot name its figure")
    return stem


def _resolved_thresholds(model, datamodule, folder: Path, device: torch.device, seed: int,
                         score_threshold: float | None,
                         operating_points: Mapping[str, OperatingPoint | None] | None) -> float | dict[str, float]:
    """``score_threshold`` when given, else each 3D stage's best-F1 score (written to
    ``operating_points.json``): from ``operating_points`` when given, else from a pass of its own."""
    if score_threshold is not None:
        return float(score_threshold)
    if not any(isinstance(stage, DetectionStage) for stage in model.stages.values()):
        return DEFAULT_SCORE_THRESHOLD  # nothing drawn from it: no pass, no file
    points = dict(operating_points) if operating_points is not None else stage_operating_points(
        model, datamodule, device, seed)
    for name, point in points.items():
        if point is None:
            log.warning("figures: %s has no true positive at IoU > %g on the validation split; its boxes are drawn "
                        "from score %g", name, OPERATING_POINT_IOU, DEFAULT_SCORE_THRESHOLD)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "operating_points.json", json.dumps(
        {name: (point.to_dict() if point else {"score": None, "iou_threshold": OPERATING_POINT_IOU})
         for name, point in points.items()}, indent=2) + "\n")
    return {name: (point.score if point else DEFAULT_SCORE_THRESHOLD) for name, point in points.items()}


def figure_writer_problem(num_scenes: int, ply: bool) -> str | None:
    """Why :func:`write_cascade_figures` would fail here with these settings, or None: asked by
    mtc-train and mtc-eval before their work, since the figures come last."""
    problem = ply_writer_missing() if num_scenes and ply else None
    if problem is None:
        return None
    return (f"viz.ply=true writes each figure's PLY with open3d, which does not import here ({problem}); "
            "install it (`make install`) or set viz.ply=false (the PNGs only)")


@torch.no_grad()
def write_cascade_figures(model, datamodule, folder, num_scenes: int, device: torch.device | str, seed: int = 0,
                          score_threshold: float | None = None, painter=None,
                          edge_step: float = DEFAULT_EDGE_STEP,
                          operating_points: Mapping[str, OperatingPoint | None] | None = None,
                          ply: bool = True) -> list[Path]:
    """Write ``<folder>/<scene>_cascade.png`` and (``ply``) ``<folder>/<scene>.ply`` (atomically) for the
    first ``num_scenes`` validation scenes, point sampling seeded by ``seed``; returns the paths, PNG then
    PLY per scene. Boxes below the threshold are neither drawn nor coloured into the points: ``score_threshold``
    for every 3D stage, or with None each stage's best-F1 score on the validation split
    (``<folder>/operating_points.json``): ``operating_points`` (those of an evaluation of the split,
    :attr:`EvaluatedResult.operating_points`), or without them from one more pass over it."""
    check_count(num_scenes, "num_scenes")  # before any work
    check_score_threshold(score_threshold, "score_threshold")
    folder, device = Path(folder), torch.device(device)
    written: list[Path] = []
    if num_scenes == 0:
        return written
    thresholds = _resolved_thresholds(model, datamodule, folder, device, seed, score_threshold, operating_points)
    if painter is not None:
        painter.eval().to(device)
    done = 0
    for outputs in validation_outputs(model, datamodule, device, seed):
        predictions = stage_predictions(model, outputs, painter)
        for index, scene in enumerate(predictions[:num_scenes - done]):
            stem = _file_stem(outputs[keys.SCENE_ID][index])
            written.append(save_png(folder / f"{stem}_cascade.png", scene_figure(outputs, index, scene, thresholds)))
            final = next((p for p in reversed(scene) if isinstance(p, DetectionPrediction)), None)
            boxes, labels, scores = (confident_detections(final, threshold_of(final, thresholds)) if final is not None
                                     else (np.zeros((0, 7)), np.zeros(0, dtype=np.int64), None))
            points = outputs[keys.POINTS][index, :, :3].cpu().numpy()
            if ply:
                written.append(write_scene_ply(folder / f"{stem}.ply", points, boxes, labels, scores, edge_step))
            done += 1
        if done >= num_scenes:
            break
    return written

"""The qualitative figures (the paper's Fig. 4): run a cascade on the first validation scenes and draw them.

Per scene, in ``folder``:

* ``<scene>_cascade.png`` -- every stage's prediction in cascade order, then the GT
  (:mod:`mtc.viz.cascade_figure`). A 2D stage shows the argmax of its class probabilities from its
  ``output_head`` (what it hands on); a 3D stage its post-processed detections, the last one the
  cascade's own (:meth:`CascadeModule.detections`, with recursion the ensemble of every pass; the
  other panels then show the last pass).
* ``<scene>.ply`` -- the scene's points coloured by the final detections, with their wireframes
  (:mod:`mtc.viz.ply`).

A painted cascade (``cascade.painter: true``, ``2d3d2d3d``) reads its first 2D prediction from points
painted by a Painter that is not one of its stages; give that Painter (:func:`cascade_painter` loads it
from ``painter.ckpt``) and its prediction on the image becomes the first panel. (The cache it painted
was computed at the scene's native size, the panel at the evaluation size: the same network, but not
bit for bit the probabilities on the points.)
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from ..data import batch as keys
from ..models.detector import DetectionStage
from ..models.segmenter import SegmentationStage
from ..viz.cascade_figure import (DEFAULT_SCORE_THRESHOLD, DetectionPrediction, SegmentationPrediction,
                                  confident_detections, scene_figure)
from ..viz.draw import save_png
from ..viz.ply import DEFAULT_EDGE_STEP, write_scene_ply
from ..viz.segmentation import argmax_labels
from .evaluate import validation_outputs

log = logging.getLogger(__name__)

__all__ = ["cascade_painter", "stage_predictions", "write_cascade_figures"]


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


def stage_predictions(model, outputs: dict, painter=None) -> list[list]:
    """Per scene of an output batch, the predictions of the figure's panels in cascade order
    (:class:`SegmentationPrediction` / :class:`DetectionPrediction`); ``painter``'s comes first."""
    per_scene: list[list] = [[] for _ in outputs[keys.SCENE_ID]]
    image_size = outputs[keys.IMAGE_SIZE].cpu()
    ordered = ([(painter.NAME, painter)] if painter is not None else []) + list(model.stages.items())
    detectors = [name for name, stage in model.stages.items() if isinstance(stage, DetectionStage)]
    for name, stage in ordered:
        if isinstance(stage, SegmentationStage):
            # The Painter is not a stage of the cascade: its logits are not in the outputs yet.
            source = {**outputs, **stage(outputs)} if stage is painter else outputs
            labels = _scene_labels(stage.probabilities(source, stage.output_head), image_size)
            for scene, scene_labels in zip(per_scene, labels):
                scene.append(SegmentationPrediction(name, scene_labels, stage.output_head))
        elif isinstance(stage, DetectionStage):
            # The last 3D stage's boxes are the cascade's detections (with recursion: of every pass).
            detections = model.detections(outputs) if name == detectors[-1] else stage.detections(outputs)
            for scene, scene_detections in zip(per_scene, detections):
                scene.append(DetectionPrediction.from_detections(name, scene_detections))
    return per_scene


def _file_stem(scene_id) -> str:
    stem = str(scene_id)
    if Path(stem).name != stem or stem in ("", ".", ".."):
        raise ValueError(f"scene id {scene_id!r} is not a plain file name; cannot name its figure")
    return stem


@torch.no_grad()
def write_cascade_figures(model, datamodule, folder, num_scenes: int, device: torch.device | str, seed: int = 0,
                          score_threshold: float = DEFAULT_SCORE_THRESHOLD, painter=None,
                          edge_step: float = DEFAULT_EDGE_STEP) -> list[Path]:
    """Write ``<folder>/<scene>_cascade.png`` and ``<folder>/<scene>.ply`` (atomically) for the first
    ``num_scenes`` validation scenes, point sampling seeded by ``seed``; returns the paths, PNG then PLY
    per scene. Boxes below ``score_threshold`` are neither drawn nor coloured into the points."""
    if num_scenes < 0:
        raise ValueError(f"num_scenes must be >= 0, got {num_scenes}")
    if not 0.0 <= score_threshold <= 1.0:
        raise ValueError(f"score_threshold must lie in [0, 1], got {score_threshold}")
    folder, device = Path(folder), torch.device(device)
    written: list[Path] = []
    if num_scenes == 0:
        return written
    if painter is not None:
        painter.eval().to(device)
    done = 0
    for outputs in validation_outputs(model, datamodule, device, seed):
        predictions = stage_predictions(model, outputs, painter)
        for index, scene in enumerate(predictions[:num_scenes - done]):
            stem = _file_stem(outputs[keys.SCENE_ID][index])
            written.append(save_png(folder / f"{stem}_cascade.png", scene_figure(outputs, index, scene, score_threshold)))
            final = next((p for p in reversed(scene) if isinstance(p, DetectionPrediction)), None)
            boxes, labels, scores = (confident_detections(final, score_threshold) if final is not None
                                     else (np.zeros((0, 7)), np.zeros(0, dtype=np.int64), None))
            points = outputs[keys.POINTS][index, :, :3].cpu().numpy()
            written.append(write_scene_ply(folder / f"{stem}.ply", points, boxes, labels, scores, edge_step))
            done += 1
        if done >= num_scenes:
            break
    return written

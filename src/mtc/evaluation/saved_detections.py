"""An evaluation's detections on disk: ``detections.npz``, every 3D stage's boxes of every scene.

The AP tables summarise; a researcher comparing against another method, drawing other pictures or
trying another metric needs the boxes themselves (VoteNet's ``eval.py --dump_dir``, MMDetection3D's
``--out``). Every evaluation of a cascade with a 3D stage writes, beside its ``table.md``, the
detections of its first seed's pass (the pass whose precision-recall curves and operating points
the report keeps): for each 3D stage in cascade order the boxes after its post-processing (the
per-class expansion, the score threshold and NMS), the last stage's being the cascade's own --
those the table's AP was computed from -- and the ground truth of each scene.

Layout (``np.load(path, allow_pickle=False)``; K detections and M GT boxes over S scenes)::

    format          "mtc-detections-1"
    scene_ids       (S,) str     the scenes, in evaluation order
    class_names     (C,) str     a label indexes this
    stages          (T,) str     the 3D stages, in cascade order; the last one is the cascade's
    seed, split                  the pass's point-sampling seed and the split evaluated
    <stage>/scene   (K,) int32   index into scene_ids
    <stage>/boxes   (K, 7) float32   [x, y, z, dx, dy, dz, yaw]: centre in upright depth coordinates
                                  (x right, y forward, z up; metres), full sizes, yaw counter-clockwise
                                  from +x (mtc.geometry.boxes)
    <stage>/scores  (K,) float32
    <stage>/labels  (K,) int64
    gt/scene, gt/boxes, gt/labels    the ground truth, the same way

:func:`load_detections` reads it back into the per-scene lists that
:func:`mtc.evaluation.evaluate_detections` takes; ``SavedDetections.evaluate()`` recomputes the
table's AP from the file alone, bit for bit (the boxes are kept in the float32 the model gave).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import ARRAY_FILE_ERRORS, atomic_write
from .detection import MAP_IOU_THRESHOLDS, DetectionResult, _to_numpy, evaluate_detections

__all__ = ["DETECTIONS_FILE", "SavedDetections", "save_detections", "load_detections"]

DETECTIONS_FILE = "detections.npz"
FORMAT = "mtc-detections-1"
GROUND_TRUTH = "gt"


def _concatenated(scenes: Sequence[Mapping], prefix: str, key: str, dtype, shape: tuple[int, ...]) -> np.ndarray:
    """``key`` of every scene as one array of ``dtype``, each scene's reshaped to ``shape`` (e.g. (-1, 7))."""
    parts = [_to_numpy(scene[key], f"{prefix} scene {index} {key}").astype(dtype, copy=False).reshape(shape)
             for index, scene in enumerate(scenes)]
    return np.concatenate(parts) if parts else np.zeros((0, *shape[1:]), dtype)


def _flatten(scenes: Sequence[Mapping], prefix: str, with_scores: bool) -> dict[str, np.ndarray]:
    """One scene list as concatenated arrays plus each box's scene index."""
    arrays = {
        f"{prefix}/scene": np.repeat(np.arange(len(scenes), dtype=np.int32), [len(s["boxes"]) for s in scenes]),
        f"{prefix}/boxes": _concatenated(scenes, prefix, "boxes", np.float32, (-1, 7)),
        f"{prefix}/labels": _concatenated(scenes, prefix, "labels", np.int64, (-1,)),
    }
    if with_scores:
        arrays[f"{prefix}/scores"] = _concatenated(scenes, prefix, "scores", np.float32, (-1,))
    return arrays


def save_detections(path: str | Path, scene_ids: Sequence[str], stages: Mapping[str, Sequence[Mapping]],
                    ground_truth: Sequence[Mapping], class_names: Sequence[str], seed: int | None = None,
                    split: str = "val") -> Path:
    """Write ``stages`` (``{stage: one dict of boxes / scores / labels per scene}``, cascade order, the
    cascade's own detections last) and ``ground_truth`` (one dict of boxes / labels per scene) of the
    scenes ``scene_ids`` to ``path`` (.npz, compressed, atomic). ValueError for lists of another length
    than ``scene_ids`` or a stage named like the ground truth's prefix."""
    scene_ids = [str(s) for s in scene_ids]
    if len(ground_truth) != len(scene_ids):
        raise ValueError(f"{path}: {len(ground_truth)} ground-truth scenes for {len(scene_ids)} scene ids")
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT), "scene_ids": np.array(scene_ids, dtype=str),
        "class_names": np.array(list(class_names), dtype=str), "stages": np.array(list(stages), dtype=str),
        "seed": np.array(-1 if seed is None else int(seed)), "split": np.array(split),
    }
    for name, scenes in stages.items():
        if name == GROUND_TRUTH or "/" in name:
            raise ValueError(f"{path}: a stage may not be named {name!r}")
        if len(scenes) != len(scene_ids):
            raise ValueError(f"{path}: stage {name!r} has {len(scenes)} scenes for {len(scene_ids)} scene ids")
        arrays.update(_flatten(scenes, name, with_scores=True))
    arrays.update(_flatten(ground_truth, GROUND_TRUTH, with_scores=False))
    with atomic_write(path) as stream:
        np.savez_compressed(stream, **arrays)
    return Path(path)


@dataclass(frozen=True)
class SavedDetections:
    """:func:`save_detections`'s file, back as per-scene lists of numpy arrays."""

    path: Path
    scene_ids: tuple[str, ...]
    class_names: tuple[str, ...]
    seed: int | None
    split: str
    stages: dict[str, list[dict[str, np.ndarray]]]   # cascade order; the last is the cascade's
    ground_truth: list[dict[str, np.ndarray]]

    @property
    def final_stage(self) -> str:
        """The stage whose detections the evaluation's table measured (the cascade's own)."""
        return list(self.stages)[-1]

    def evaluate(self, stage: str | None = None,
                 iou_thresholds: Sequence[float] = MAP_IOU_THRESHOLDS) -> DetectionResult:
        """The AP of ``stage``'s detections (default: the cascade's) against the saved ground truth."""
        name = self.final_stage if stage is None else stage
        if name not in self.stages:
            raise KeyError(f"{self.path}: no stage {name!r}; it holds {', '.join(self.stages)}")
        return evaluate_detections(self.stages[name], self.ground_truth, list(self.class_names),
                                   iou_thresholds=tuple(iou_thresholds), scene_order=self.scene_ids)


def _split_by_scene(data, prefix: str, count: int, with_scores: bool) -> list[dict[str, np.ndarray]]:
    scene = data[f"{prefix}/scene"]
    boxes, labels = data[f"{prefix}/boxes"], data[f"{prefix}/labels"]
    scores = data[f"{prefix}/scores"] if with_scores else None
    if boxes.ndim != 2 or boxes.shape[1] != 7 or not (len(scene) == len(boxes) == len(labels)) or (
            scores is not None and len(scores) != len(boxes)):
        raise ValueError(f"arrays of {prefix!r} disagree in shape: scene {scene.shape}, boxes {boxes.shape}, "
                         f"labels {labels.shape}" + ("" if scores is None else f", scores {scores.shape}"))
    if len(scene) and (scene.min() < 0 or scene.max() >= count or np.any(np.diff(scene) < 0)):
        raise ValueError(f"{prefix}/scene must index the {count} scenes in order")
    bounds = np.searchsorted(scene, np.arange(count + 1))
    scenes = []
    for start, stop in zip(bounds[:-1], bounds[1:]):
        entry = {"boxes": boxes[start:stop], "labels": labels[start:stop]}
        if scores is not None:
            entry["scores"] = scores[start:stop]
        scenes.append(entry)
    return scenes


def load_detections(path: str | Path) -> SavedDetections:
    """Read a ``detections.npz``; ValueError naming the file when it is not one (or is corrupt)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if "format" not in data or str(data["format"]) != FORMAT:
                raise ValueError(f"no {FORMAT!r} format marker")
            scene_ids = tuple(data["scene_ids"].tolist())
            names = data["stages"].tolist()
            stages = {name: _split_by_scene(data, name, len(scene_ids), with_scores=True) for name in names}
            ground_truth = _split_by_scene(data, GROUND_TRUTH, len(scene_ids), with_scores=False)
            seed = int(data["seed"])
            return SavedDetections(path=path, scene_ids=scene_ids, class_names=tuple(data["class_names"].tolist()),
                                   seed=None if seed < 0 else seed, split=str(data["split"]), stages=stages,
                                   ground_truth=ground_truth)
    except ARRAY_FILE_ERRORS as error:
        raise ValueError(f"{path}: not a readable {DETECTIONS_FILE} ({error})") from None

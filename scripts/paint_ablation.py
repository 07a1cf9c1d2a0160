"""Does a painted cascade read its paint? Each 3D stage's AP on the validation split with the points as
painted and with their paint zeroed (every stage then sees the zeroed points), per point-sampling seed.

    python scripts/paint_ablation.py RUN [RUN ...] [--seeds 0 1]

RUN: a painted cascade's run folder (2d3d2d3d, 2d3d_x3: its checkpoints/last.ckpt and its painter
cache, as mtc-train left them). Used for docs/results.md's 2d3d2d3d rows.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mtc.data.batch import POINT_BASE_CHANNELS
from mtc.engine.build import build_datamodule
from mtc.engine.checkpoint import load_model
from mtc.engine.evaluate import evaluation_loader, move_batch, stage_detections
from mtc.evaluation import evaluate_detections
from mtc.models.detector import ground_truth_per_scene


@torch.no_grad()
def stage_figures(model, datamodule, seed: int, zero_paint: bool) -> dict[str, dict[str, float]]:
    """{3D stage: its flat detection figures} of one pass over the validation split."""
    model.eval()
    datamodule.set_sampling_seed(seed)
    detections: dict[str, list] = {}
    ground_truth: list = []
    scene_ids: list[str] = []
    for batch in evaluation_loader(datamodule, "val"):
        batch = move_batch(batch, torch.device("cpu"))
        if zero_paint:
            points = batch["points"].clone()
            points[..., POINT_BASE_CHANNELS:] = 0
            batch["points"] = points
        outputs = model(batch)
        for name, scenes in stage_detections(model, outputs).items():
            detections.setdefault(name, []).extend(scenes)
        ground_truth += ground_truth_per_scene(outputs)
        scene_ids += [str(scene) for scene in outputs["scene_id"]]
    return {name: evaluate_detections(scenes, ground_truth, list(model.class_names),
                                      scene_order=scene_ids).to_flat_dict()
            for name, scenes in detections.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    args = parser.parse_args(argv)
    for run in args.runs:
        model, cfg = load_model(run / "checkpoints" / "last.ckpt")
        if not cfg.data.get("painter_cache_dir"):
            parser.error(f"{run}: not a painted cascade (its configuration has no data.painter_cache_dir)")
        datamodule = build_datamodule(cfg)
        datamodule.setup("validate")
        for zero_paint in (False, True):
            for seed in args.seeds:
                figures = stage_figures(model, datamodule, seed, zero_paint)
                print(f"{run.name} {'paint zeroed' if zero_paint else 'painted     '} seed {seed}: " + " | ".join(
                    f"{name} AP@0.25 {100 * f['AP@0.25']:.1f} AP@0.50 {100 * f['AP@0.50']:.1f} mAP {100 * f['mAP']:.1f}"
                    for name, f in figures.items()), flush=True)


if __name__ == "__main__":
    main()

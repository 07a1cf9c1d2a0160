"""``mtc-train``'s body: build everything from the composed configuration, fit, evaluate, report."""

from __future__ import annotations

from pathlib import Path

import pytorch_lightning as pl
from omegaconf import DictConfig, OmegaConf

from ..io import atomic_write_text
from .build import build_datamodule, build_model, build_trainer
from .evaluate import evaluate_model, headline, write_pictures
from .pointpainting import needs_painting, prepare_painted_data
from .report import print_config, report_model_evaluation


def train(cfg: DictConfig) -> float | None:
    """Train the configured cascade; returns what a sweep optimises (3D mAP, or the last 2D stage's
    mIoU for a 2D-only cascade), if evaluated. A painted cascade without a painter cache trains and
    runs its Painter first (:mod:`mtc.engine.pointpainting`)."""
    if needs_painting(cfg):
        cfg = prepare_painted_data(cfg, train)
    print_config(cfg)
    pl.seed_everything(cfg.seed, workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(output_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))

    datamodule = build_datamodule(cfg)
    model = build_model(cfg)
    trainer = build_trainer(cfg)
    trainer.fit(model, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))

    if not cfg.get("evaluate", True) or not trainer.is_global_zero:
        return None
    result = evaluate_model(model, datamodule, seeds=list(cfg.eval.seeds), device=trainer.strategy.root_device,
                            iou_thresholds=cfg.eval.get("iou_thresholds"))
    report_model_evaluation(model, result, output_dir / "evaluation", title=f"cascade {cfg.cascade.name}")
    write_pictures(model, datamodule, output_dir / "evaluation" / "pictures", cfg.eval.get("pictures", 0),
                   device=trainer.strategy.root_device)
    figure = headline(model, result)
    return None if figure is None else figure[1]

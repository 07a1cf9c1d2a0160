"""``eval.variants``: inference-time ablations evaluated on a run's trained weights.

Each variant (name -> override strings) is the model rebuilt from its stored configuration with the
overrides applied -- what ``mtc-eval CKPT key=value`` does -- and evaluated into
``evaluation/variants/<name>/`` (the report and ``overrides.json``). Points per RoI, recursions and
test-time fusion are variants, not retrainings. :func:`check_variants` runs before training, so that
a bad override fails in seconds, not after the fit.
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ..cli.values import override_key
from ..io import atomic_write_text
from .build import ConfigError, build_datamodule, weight_shapes
from .checkpoint import CheckpointError, config_from_checkpoint, model_with_weights
from .evaluate import evaluate_model, headline
from .report import report_model_evaluation


VARIANTS_DIR = "variants"


def check_variants(cfg: DictConfig) -> dict[str, list[str]]:
    """``eval.variants`` as plain lists, after checking that every name is a folder name, every
    override applies to this run's configuration, and the run's weights will fit every variant's
    network (the same names and shapes: a variant changes inference settings only); a
    :class:`ConfigError` names the variant."""
    node = cfg.eval.get("variants")
    variants = {} if node is None else OmegaConf.to_container(node, resolve=True)
    stored = OmegaConf.to_container(cfg, resolve=True)
    for name, overrides in variants.items():
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise ConfigError(f"eval.variants: {name!r} is not a usable folder name for evaluation/variants/")
        if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
            raise ConfigError(f"eval.variants.{name}: expected a list of key=value strings, got {overrides!r}")
        try:
            config_from_checkpoint({"mtc_config": stored}, overrides)
        except ConfigError as error:
            raise ConfigError(f"eval.variants.{name}: {error}") from error
    if variants:  # the trained weights must fit each variant's network, or it fails after the training
        shapes = weight_shapes(cfg)
        for name, overrides in variants.items():
            try:  # a constructor's refusal of a variant's value (refiner.eval_points_per_roi=0)
                variant = weight_shapes(config_from_checkpoint({"mtc_config": stored}, overrides))
            except ConfigError as error:
                raise ConfigError(f"eval.variants.{name}: {error}") from error
            changed = sorted(key for key in shapes.keys() | variant.keys() if shapes.get(key) != variant.get(key))
            if changed:
                raise ConfigError(f"eval.variants.{name}: {overrides} change the network's shape "
                                  f"({', '.join(changed[:3])}{', ...' if len(changed) > 3 else ''}), which only a "
                                  f"retraining can; a variant may only change inference settings")
    return variants


def rebuild_with_overrides(model, overrides: list[str]):
    """(a new model with ``model``'s weights, built from its stored configuration with ``overrides``
    applied; that configuration) -- :func:`mtc.engine.checkpoint.load_model` without the file."""
    cfg = config_from_checkpoint({"mtc_config": model.mtc_config}, overrides)
    try:
        return model_with_weights(cfg, model.state_dict(), f"overrides {overrides}"), cfg
    except CheckpointError as error:
        if "weights do not fit" not in str(error):  # not a shape: the weights themselves (NaN)
            raise ConfigError(f"eval.variants: {error}") from error
        raise ConfigError(f"{error}: they change the network's shape, which only a retraining can; a variant "
                          f"may only change inference settings") from error


def evaluate_variant(model, datamodule, name: str, overrides: list[str], folder: Path, device) -> dict:
    """Evaluate one of ``eval.variants`` on ``model``'s weights; write its report and overrides.json."""
    variant, cfg = rebuild_with_overrides(model, overrides)
    if any(override_key(o).startswith("data.") for o in overrides):  # the variant reads other data
        datamodule = build_datamodule(cfg)
        datamodule.prepare_data()
    result = evaluate_model(variant, datamodule, seeds=list(cfg.eval.seeds), device=device,
                            iou_thresholds=cfg.eval.get("iou_thresholds"),
                            keep_detections=cfg.eval.get("detections", True))
    report_model_evaluation(variant, result, folder, title=f"cascade {cfg.cascade.name}, variant {name}")
    atomic_write_text(folder / "overrides.json", json.dumps(overrides, indent=2))
    figure = headline(variant, result)
    return dict([figure]) if figure else {}

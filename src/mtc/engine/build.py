"""Configuration -> objects. The only place that knows how config groups map onto constructors."""

from __future__ import annotations

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from ..models.stage import Stage

# The cascades this version builds, by their stage lists (conf/cascade/*.yaml).
SUPPORTED_STAGE_LISTS = {("proposer",): "3d"}


class ConfigError(ValueError):
    """A configuration that composes but cannot be built; the message names the key."""


def recipe_kwargs(cfg: DictConfig) -> dict:
    """The optimiser pieces a stage takes from the ``recipe`` group."""
    recipe = cfg.recipe
    return {
        "optimizer": instantiate(recipe.optimizer),
        "scheduler": instantiate(recipe.scheduler) if recipe.get("scheduler") is not None else None,
        "weight_decay": OmegaConf.to_container(recipe.weight_decay, resolve=True),
    }


def build_model(cfg: DictConfig) -> Stage:
    stages = tuple(cfg.cascade.stages)
    if stages not in SUPPORTED_STAGE_LISTS:
        raise ConfigError(f"cascade.stages={list(stages)} is not a cascade this version can build "
                          f"(supported: {[list(s) for s in SUPPORTED_STAGE_LISTS]})")
    thresholds = cfg.get("eval", {}).get("iou_thresholds")
    model = instantiate(cfg.proposer, eval_iou_thresholds=thresholds, **recipe_kwargs(cfg))
    model.mtc_config = OmegaConf.to_container(cfg, resolve=True)
    return model


def build_datamodule(cfg: DictConfig):
    return instantiate(cfg.data)


def build_callbacks(cfg: DictConfig) -> list:
    return [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c is not None and "_target_" in c]


def build_loggers(cfg: DictConfig) -> list:
    return [instantiate(c) for c in (cfg.get("logger") or {}).values() if c is not None and "_target_" in c]


def build_trainer(cfg: DictConfig, **overrides):
    loggers = build_loggers(cfg)
    callbacks = build_callbacks(cfg)
    if not loggers:
        # Lightning refuses a LearningRateMonitor without a logger; with logger=none it has nothing to do.
        from pytorch_lightning.callbacks import LearningRateMonitor

        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    return instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False, **overrides)

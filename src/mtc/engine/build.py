"""Configuration -> objects. The only place that knows how config groups map onto constructors."""

from __future__ import annotations

from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from ..models.cascade import CascadeModule

# The stage kinds a cascade is made of; each is built from the config group of the same name.
STAGE_GROUPS = ("painter", "proposer", "seg3dto2d")
# A stage config may name a checkpoint to start from: ``<stage>.ckpt=PATH`` (e.g. a trained Painter).
INIT_CHECKPOINT_KEY = "ckpt"


class ConfigError(ValueError):
    """A configuration that composes but cannot be built; the message names the key."""


def recipe_kwargs(cfg: DictConfig) -> dict:
    """The optimiser pieces the cascade takes from the ``recipe`` group."""
    recipe = cfg.recipe
    return {
        "optimizer": instantiate(recipe.optimizer),
        "scheduler": instantiate(recipe.scheduler) if recipe.get("scheduler") is not None else None,
        "weight_decay": OmegaConf.to_container(recipe.weight_decay, resolve=True),
    }


def cascade_stage_names(cfg: DictConfig) -> list[str]:
    stages = list(cfg.cascade.stages)
    unknown = [name for name in stages if name not in STAGE_GROUPS]
    if unknown or not stages or len(set(stages)) != len(stages):
        raise ConfigError(f"cascade.stages={stages}: a cascade is a non-empty list of distinct stages from "
                          f"{list(STAGE_GROUPS)}" + (f" ({unknown} unknown)" if unknown else ""))
    return stages


def build_stage(cfg: DictConfig, name: str, load_init_weights: bool = True):
    node = cfg.get(name)
    if node is None:
        raise ConfigError(f"cascade.stages lists {name!r} but the configuration has no {name!r} group: "
                          f"add `- {name}: <option>` to the defaults or `+{name}=<option>`")
    node = OmegaConf.to_container(node, resolve=True)
    init_checkpoint = node.pop(INIT_CHECKPOINT_KEY, None)
    extra = {}
    if name == "proposer":
        extra["eval_iou_thresholds"] = cfg.get("eval", {}).get("iou_thresholds")
    stage = instantiate(node, **extra)
    if init_checkpoint is not None and load_init_weights:
        from .checkpoint import load_stage_weights

        load_stage_weights(stage, name, init_checkpoint)
    return stage


def build_model(cfg: DictConfig, load_init_weights: bool = True) -> CascadeModule:
    """The cascade of ``cfg.cascade.stages``. ``load_init_weights=False`` skips the stages' ``ckpt``
    (a checkpoint being restored brings all weights itself)."""
    stages = {name: build_stage(cfg, name, load_init_weights) for name in cascade_stage_names(cfg)}
    model = CascadeModule(stages, name=str(cfg.cascade.name), **recipe_kwargs(cfg))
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

"""Configuration -> objects. The only place that knows how config groups map onto constructors."""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from ..cli.values import override_key
from ..models.cascade import GRADIENT_CLIP_SCOPES, CascadeModule

# The stage kinds a cascade is made of; each is built from the config group of the same name.
STAGE_GROUPS = ("painter", "proposer", "seg3dto2d", "refiner")
# A stage config may name a checkpoint to start from: ``<stage>.ckpt=PATH`` (e.g. a trained Painter).
INIT_CHECKPOINT_KEY = "ckpt"
# Keys of a stage's config that say how its run prepares the stage, not what the stage is
# (painter.cross_fit_folds: mtc.engine.pointpainting).
PREPARATION_KEYS = ("cross_fit_folds",)


class ConfigError(ValueError):
    """A configuration that composes but cannot be built; the message names the key."""


def instantiation_reason(error: Exception) -> str:
    """The stage's own message inside Hydra's InstantiationException ("Error in call to target
    'mtc....Refiner': ValueError('Refiner: fusion_test must be one of ...')"), else the error's text."""
    from hydra.errors import InstantiationException

    while isinstance(error, InstantiationException) and error.__cause__ is not None and str(error.__cause__):
        error = error.__cause__
    return str(error)


def with_atomic_checkpoints(plugins) -> list:
    """The trainer's plugins (None, one, or a list), with :class:`AtomicCheckpointIO` added unless one
    of them writes the checkpoints itself: a SLURM environment or precision plugin used to drop it,
    and a kill during a save could leave a truncated last.ckpt."""
    from pytorch_lightning.plugins.io import CheckpointIO

    from .checkpoint_io import AtomicCheckpointIO

    plugins = [] if plugins is None else list(plugins) if isinstance(plugins, (list, tuple, ListConfig)) else [plugins]
    if not any(isinstance(plugin, CheckpointIO) for plugin in plugins):
        plugins.append(AtomicCheckpointIO())
    return plugins


def _instantiate(group: str, node, **kwargs):
    """``instantiate(node)``, where a constructor's refusal of a value is the user's to fix: a
    :class:`ConfigError` naming the config group and the constructor's reason, not a traceback."""
    from hydra.errors import InstantiationException

    try:
        return instantiate(node, **kwargs)
    except InstantiationException as error:
        raise ConfigError(f"{group}: {instantiation_reason(error)}") from error


def overrides_of_absent_stages(cfg: DictConfig, overrides: list[str]) -> list[str]:
    """The ``<stage>.key=value`` overrides whose stage the cascade does not build, so that they change
    nothing (``refiner.fusion_test=dl3`` on a 3d cascade). The painter group is left out: a painted
    cascade's Painter is a run of its own, configured from that group though not one of the stages."""
    stages = set(cfg.cascade.stages)
    absent = []
    for override in overrides:
        group, dot, _ = override_key(override).partition(".")
        if dot and group in STAGE_GROUPS and group != "painter" and group not in stages:
            absent.append(override)
    return absent


# The Refiner's keys that only say how it fuses a 2D stage (mtc.models.refiner): they change nothing
# when refiner.segmentation_stage is null.
REFINER_FUSION_KEYS = ("fusion_train", "fusion_test", "fusion_dropout", "fusion_gradient", "num_seg_classes",
                       "dl3_feature_channels")


def overrides_of_unfused_refiner(cfg: DictConfig, overrides: list[str]) -> list[str]:
    """The ``refiner.<fusion key>=value`` overrides of a Refiner that fuses no 2D stage
    (``mtc-eval 3d3d.ckpt refiner.fusion_test=zeros`` would print the stored table as the diagnostic's)."""
    if "refiner" not in cfg.cascade.stages or OmegaConf.select(cfg, "refiner.segmentation_stage") is not None:
        return []
    fusion_keys = {f"refiner.{key}" for key in REFINER_FUSION_KEYS}
    return [override for override in overrides if override_key(override) in fusion_keys]


def overrides_that_change_nothing(cfg: DictConfig, overrides: list[str]) -> list[str]:
    """What mtc-eval (an error) and mtc-train (a warning) say of the overrides that would leave the run
    as it was: one line per reason, each naming its overrides."""
    messages = []
    absent = overrides_of_absent_stages(cfg, overrides)
    if absent:
        messages.append(f"{', '.join(absent)}: cascade {cfg.cascade.name} has no such stage "
                        f"(its stages: {', '.join(cfg.cascade.stages)}), so this changes nothing")
    unfused = overrides_of_unfused_refiner(cfg, overrides)
    if unfused:
        messages.append(f"{', '.join(unfused)}: the Refiner of cascade {cfg.cascade.name} fuses no 2D stage "
                        "(refiner.segmentation_stage is null), so this changes nothing")
    return messages


def recipe_kwargs(cfg: DictConfig) -> dict:
    """The optimiser pieces the cascade takes from the ``recipe`` group, tried on one parameter: the
    optimiser is made at the start of the fit, which must not be where ``recipe.optimizer.lr=-1``
    (after a painted cascade's Painter, say) is refused."""
    recipe = cfg.recipe
    optimizer = _instantiate("recipe.optimizer", recipe.optimizer)
    scheduler = _instantiate("recipe.scheduler", recipe.scheduler) if recipe.get("scheduler") is not None else None
    weight_decay = OmegaConf.to_container(recipe.weight_decay, resolve=True)
    try:
        groups = [{"params": [torch.nn.Parameter(torch.zeros(1))], "weight_decay": decay}
                  for decay in (weight_decay or {}).values()] or [torch.nn.Parameter(torch.zeros(1))]
        trial = optimizer(groups)
        if scheduler is not None:
            scheduler(trial)
    except (ValueError, TypeError) as error:
        raise ConfigError(f"recipe: the optimiser or its schedule refuses these settings: {error}") from error
    # .get: the configurations stored in checkpoints from before the key clip globally.
    clip_scope = recipe.get("gradient_clip_scope", "global")
    if clip_scope not in GRADIENT_CLIP_SCOPES:
        raise ConfigError(f"recipe.gradient_clip_scope={clip_scope}: must be one of {', '.join(GRADIENT_CLIP_SCOPES)}")
    return {"optimizer": optimizer, "scheduler": scheduler, "weight_decay": weight_decay,
            "gradient_clip_scope": clip_scope}


def cascade_stage_names(cfg: DictConfig) -> list[str]:
    stages = list(cfg.cascade.stages)
    unknown = [name for name in stages if name not in STAGE_GROUPS]
    if unknown or not stages or len(set(stages)) != len(stages):
        raise ConfigError(f"cascade.stages={stages}: a cascade is a non-empty list of distinct stages from "
                          f"{list(STAGE_GROUPS)}" + (f" ({unknown} unknown)" if unknown else ""))
    return stages


def fill_input_widths(cfg: DictConfig, name: str, node: dict) -> None:
    """Shapes propagate from stage to stage: an input width left ``null`` in a stage's config is set
    from what feeds that stage (the data's painted channels, the fusion mode, the fused 2D source)."""
    from ..data.classes import NUM_CLASSES, NUM_SEG_CLASSES
    from ..geometry import GEOMETRIC_FEATURE_DIM
    from ..models.fusion import fusion_channels
    from ..models.painter import RGBD_CHANNELS
    from ..models.refiner import fused_channels

    network = node.get("network") or {}
    if name == "proposer" and network.get("backbone", {}).get("input_feature_dim", 0) is None:
        # height + the painted class probabilities of the data
        network["backbone"]["input_feature_dim"] = 1 + int(cfg.data.get("painter_channels") or 0)
    elif name == "seg3dto2d" and network.get("backbone", {}).get("in_channels", 0) is None:
        mode = (node.get("fusion") or {}).get("mode", "fuse")
        extra = 0 if mode == "drop" else fusion_channels(int(node.get("num_object_classes", NUM_CLASSES)))
        network["backbone"]["in_channels"] = RGBD_CHANNELS + extra
    elif name == "refiner" and network.get("in_channels", 0) is None:
        network["in_channels"] = GEOMETRIC_FEATURE_DIM + fused_channels(
            node.get("segmentation_stage"), node.get("fusion_train", "aux"),
            int(node.get("num_seg_classes", NUM_SEG_CLASSES)), int(node.get("dl3_feature_channels", 128)))


def _skip_pretrained(node) -> None:
    """No ``pretrained`` weights for a model whose weights a checkpoint brings: they would be read
    (downloaded, for ``imagenet``) only to be overwritten, and a file moved since would stop it."""
    if isinstance(node, dict):
        if node.get("pretrained") is not None:
            node["pretrained"] = None
        for value in node.values():
            _skip_pretrained(value)
    elif isinstance(node, list):
        for value in node:
            _skip_pretrained(value)


def build_stage(cfg: DictConfig, name: str, load_init_weights: bool = True):
    node = cfg.get(name)
    if node is None:
        raise ConfigError(f"cascade.stages lists {name!r} but the configuration has no {name!r} group: "
                          f"add `- {name}: <option>` to the defaults or `+{name}=<option>`")
    node = OmegaConf.to_container(node, resolve=True)
    init_checkpoint = node.pop(INIT_CHECKPOINT_KEY, None)
    for key in PREPARATION_KEYS:
        node.pop(key, None)
    fill_input_widths(cfg, name, node)
    if not load_init_weights:
        _skip_pretrained(node)
    extra = {}
    if name in ("proposer", "refiner"):  # the 3D stages measure AP
        extra["eval_iou_thresholds"] = cfg.get("eval", {}).get("iou_thresholds")
    stage = _instantiate(name, node, **extra)
    if init_checkpoint is not None and load_init_weights:
        from .checkpoint import CheckpointError, load_stage_weights

        try:
            load_stage_weights(stage, name, init_checkpoint)
        except CheckpointError as error:  # the file's own words, and the key that named it
            raise CheckpointError(f"{name}.{INIT_CHECKPOINT_KEY}={init_checkpoint}: {error}") from error
    return stage


def compose_run(overrides: list[str], root_dir: str | Path, output_dir: str | Path) -> DictConfig:
    """``conf/train.yaml`` composed with ``overrides`` as ``mtc-train`` would, outside a Hydra run (for
    scripts, notebooks and tests): ``paths.root_dir`` is ``root_dir`` (data and outputs resolve under
    it), the run's folder is ``output_dir``, and Hydra's config singleton is installed so that the
    ``${hydra:...}`` interpolations resolve.

    Example::

        cfg = compose_run(["cascade=3d2d3d", "trainer.max_steps=5"], root_dir=".", output_dir="outputs/try")
        model, datamodule = build_model(cfg), build_datamodule(cfg)
    """
    from hydra import compose, initialize_config_module
    from hydra.core.hydra_config import HydraConfig

    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(root_dir)
        cfg.paths.output_dir = str(output_dir)   # not via ${hydra:}: a later composition re-installs that
        cfg.hydra.runtime.output_dir = str(output_dir)
        cfg.hydra.job.num = 0
    HydraConfig.instance().set_config(cfg)
    return cfg


def build_model(cfg: DictConfig, load_init_weights: bool = True) -> CascadeModule:
    """The cascade of ``cfg.cascade.stages``. ``load_init_weights=False`` skips the stages' ``ckpt``
    and the 2D backbones' ``pretrained`` weights (a checkpoint being restored brings all weights itself)."""
    stages = {name: build_stage(cfg, name, load_init_weights) for name in cascade_stage_names(cfg)}
    cascade = cfg.cascade
    recipe = recipe_kwargs(cfg)
    try:
        model = CascadeModule(stages, name=str(cascade.name), recursions=int(cascade.get("recursions", 1)),
                              repaint_from=cascade.get("repaint_from"),
                              repaint_head=cascade.get("repaint_head", "dl3+aux"), **recipe)
    except ValueError as error:
        raise ConfigError(f"cascade: {error}") from error
    model.mtc_config = OmegaConf.to_container(cfg, resolve=True)
    return model


def with_stand_in_paint(cfg: DictConfig) -> DictConfig:
    """``cfg`` with ``data.painter_channels`` set to the Painter's classes where a painted cascade
    does not know them yet (only its painting gives them): enough to build the stages."""
    from ..data.classes import NUM_SEG_CLASSES

    if not cfg.cascade.get("painter", False) or cfg.data.get("painter_channels") is not None:
        return cfg
    preview = copy.deepcopy(cfg)
    with open_dict(preview):
        preview.data.painter_channels = int(preview.painter.get("num_classes") or NUM_SEG_CLASSES)
    return preview


def weight_shapes(cfg: DictConfig) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of the weights of the model ``cfg`` describes, built without reading any file."""
    model = build_model(with_stand_in_paint(cfg), load_init_weights=False)
    return {key: tuple(value.shape) for key, value in model.state_dict().items()}


def build_datamodule(cfg: DictConfig):
    return _instantiate("data", cfg.data)


def checkpoint_callback_configs(cfg: DictConfig) -> list[DictConfig]:
    """The configured checkpoint callbacks (a ``ModelCheckpoint`` ``_target_``), before any is built:
    where a run's checkpoints go, and where ``ckpt_path=last`` looks."""
    return [callback for callback in (cfg.get("callbacks") or {}).values()
            if isinstance(callback, DictConfig) and str(callback.get("_target_", "")).endswith("ModelCheckpoint")]


def build_callbacks(cfg: DictConfig) -> list:
    return [_instantiate(f"callbacks.{name}", c) for name, c in (cfg.get("callbacks") or {}).items()
            if c is not None and "_target_" in c]


def build_loggers(cfg: DictConfig) -> list:
    return [_instantiate(f"logger.{name}", c) for name, c in (cfg.get("logger") or {}).items()
            if c is not None and "_target_" in c]


def build_trainer(cfg: DictConfig, **overrides):
    """The configured Trainer, plus what every mtc run needs: atomic checkpoint writes
    (:class:`~mtc.engine.checkpoint_io.AtomicCheckpointIO`, unless a given plugin is a CheckpointIO) and the
    callbacks of an exact resume (:func:`~mtc.engine.resume.resume_callbacks`). Sets PyTorch's
    ``fill_uninitialized_memory`` from the configuration's key of that name."""
    from pytorch_lightning.callbacks import LearningRateMonitor, ProgressBar

    from .resume import resume_callbacks

    trainer_cfg = cfg.trainer
    if str(trainer_cfg.get("accelerator")) in ("gpu", "cuda") and not torch.cuda.is_available():
        # Lightning's own error ("No supported gpu backend found!") names neither the key nor the way out.
        raise ConfigError(f"trainer.accelerator={trainer_cfg.accelerator}, but torch sees no CUDA GPU here: the "
                          "GPU presets (trainer=gpu, experiment=sunrgbd_paper_*, synthetic_benchmark) pick it; "
                          "add trainer=cpu to run on the CPU")
    if trainer_cfg.get("sync_batchnorm") and str(trainer_cfg.get("accelerator")) == "cpu":
        raise ConfigError("trainer.sync_batchnorm=true needs GPUs (torch's SyncBatchNorm has no CPU kernel): "
                          "add trainer.sync_batchnorm=false to a CPU (gloo) DDP run")
    loggers = build_loggers(cfg)
    callbacks = build_callbacks(cfg)
    if not loggers:
        # Lightning refuses a LearningRateMonitor without a logger; with logger=none it has nothing to do.
        callbacks = [c for c in callbacks if not isinstance(c, LearningRateMonitor)]
    if not trainer_cfg.get("enable_progress_bar", True):
        # Lightning refuses a progress bar callback when the bar is switched off.
        callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
    present = {type(c) for c in callbacks}
    callbacks += [c for c in resume_callbacks() if type(c) not in present]
    overrides["plugins"] = with_atomic_checkpoints(
        overrides["plugins"] if "plugins" in overrides else _instantiate("trainer.plugins", trainer_cfg.get("plugins")))
    if trainer_cfg.get("plugins") is not None:  # given as built: one plugin's mapping would not merge with the list
        trainer_cfg = copy.deepcopy(cfg).trainer
        with open_dict(trainer_cfg):
            trainer_cfg.plugins = None
    trainer = _instantiate("trainer", trainer_cfg, callbacks=callbacks, logger=loggers or False, **overrides)
    # Process-wide, like the deterministic mode Lightning has just set (trainer.deterministic); it acts only there.
    torch.utils.deterministic.fill_uninitialized_memory = bool(cfg.get("fill_uninitialized_memory", True))
    return trainer

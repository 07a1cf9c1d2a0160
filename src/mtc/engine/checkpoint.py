"""Loading checkpoints safely: ``torch.load(weights_only=True)`` and the configuration stored inside.

A checkpoint from elsewhere cannot run code on load: only tensors and plain containers are read.
The model is rebuilt from ``checkpoint["mtc_config"]`` -- the configuration it was trained with --
never from today's defaults; overrides (``fusion.test=dl3``) apply on top of it. That rebuild
instantiates the stored ``_target_`` names, so a stored configuration may name only the classes of
mtc's own configuration files outside the sections never built from it (trainer, callbacks, loggers;
an edited one could name ``numpy.savetxt`` and write any file);
``MTC_TRUSTED_TARGETS`` (comma-separated names; ``package.`` trusts a whole package) adds those of
a user's own components.
"""

from __future__ import annotations

import functools
import os
import re
import zipfile
from importlib import resources
from pathlib import Path

import torch
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from .build import ConfigError, build_model
from .schema import TOP_LEVEL_KEYS


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file (a run's is <run>/checkpoints/last.ckpt)")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file does not exist")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # pickle refuses unsafe content, zip/EOF errors for truncated files
        raise CheckpointError(f"{path}: cannot read the checkpoint safely: {_unreadable_because(path, error)}") from error
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no state_dict)")
    if "mtc_config" not in checkpoint:
        raise CheckpointError(f"{path}: has no stored mtc configuration; it was not written by mtc-train")
    if not isinstance(checkpoint["mtc_config"], dict):
        raise CheckpointError(f"{path}: its stored mtc configuration is a {type(checkpoint['mtc_config']).__name__}, "
                              "not a mapping; it was not written by mtc-train")
    _check_stored_targets(checkpoint["mtc_config"], path)
    return checkpoint


TRUSTED_TARGETS_VARIABLE = "MTC_TRUSTED_TARGETS"
# Never instantiated from a stored configuration (a run's own callbacks may name its own classes);
# every other section is checked, so that one added later is covered without a word here.
NEVER_REBUILT_SECTIONS = ("trainer", "callbacks", "logger", "hydra")


@functools.cache
def configured_targets() -> frozenset[str]:
    """Every ``_target_`` that mtc's own configuration files name."""
    pattern = re.compile(r"^\s*_target_:\s*([\w.]+)", re.MULTILINE)
    conf = resources.files("mtc") / "conf"
    found: set[str] = set()
    stack = [conf]
    while stack:
        for entry in stack.pop().iterdir():
            if entry.is_dir():
                stack.append(entry)
            elif entry.name.endswith(".yaml"):
                found.update(pattern.findall(entry.read_text()))
    return frozenset(found)


def _trusted(target: str) -> bool:
    if target in configured_targets():
        return True
    extra = [name.strip() for name in os.environ.get(TRUSTED_TARGETS_VARIABLE, "").split(",") if name.strip()]
    return any(target == name or (name.endswith(".") and target.startswith(name)) for name in extra)


def _check_stored_targets(config, path: Path, where: str = "") -> None:
    """Every ``_target_`` outside the sections never built from a stored configuration (the
    stages, the data and the recipe's optimizer and scheduler are)."""
    if isinstance(config, dict):
        for key, value in config.items():
            if not where and key in NEVER_REBUILT_SECTIONS:
                continue
            if key == "_target_" and not (isinstance(value, str) and _trusted(value)):
                raise CheckpointError(
                    f"{path}: its stored configuration would instantiate {value!r} ({where}_target_), which "
                    f"no mtc configuration names; a checkpoint's configuration may name only mtc's own "
                    f"classes (set {TRUSTED_TARGETS_VARIABLE}={value} if it is a component of yours)")
            _check_stored_targets(value, path, f"{where}{key}.")
    elif isinstance(config, (list, tuple)):
        for index, value in enumerate(config):
            _check_stored_targets(value, path, f"{where}{index}.")


def _unreadable_because(path: Path, error: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` failed, in words that fit the file; torch's own message
    would advise ``weights_only=False``, which mtc never does."""
    if not zipfile.is_zipfile(path):
        return "not a zip archive, as every checkpoint torch.save writes is (truncated, corrupt, or another kind of file)"
    detail = str(error)
    if "WeightsUnpickler error:" in detail:
        reason = detail.split("WeightsUnpickler error:", 1)[1].strip().splitlines()[0]
        return (f"it holds objects that a weights_only load refuses ({reason}); checkpoints of mtc-train hold only "
                "tensors and plain values, and mtc never loads a file with weights_only=False")
    return f"{type(error).__name__}: {detail.strip().splitlines()[0] if detail.strip() else 'no message'}"


def config_from_checkpoint(checkpoint: dict, overrides: list[str] | None = None) -> DictConfig:
    """The stored configuration with ``key=value`` overrides applied. The stored configuration is
    complete (every key the model was built from), so ``key=value`` may only change existing keys.
    ``+key=value`` adds a key it lacks -- an option mtc gained after the checkpoint was written, which
    the stored model was built without (its constructor's default) -- under an existing group."""
    cfg = OmegaConf.create(checkpoint["mtc_config"])
    OmegaConf.set_struct(cfg, True)
    for override in overrides or []:
        key, separator, value = override.partition("=")
        if not separator or not key.lstrip("+"):
            raise ConfigError(f"override {override!r} is not of the form key=value")
        if key.startswith("+"):
            cfg = _add_key(cfg, key[1:], value, override)
            continue
        try:
            stored = OmegaConf.select(cfg, key, default=_ABSENT)
        except OmegaConfBaseException:  # a path through a list or a value: the merge below says so
            stored = _ABSENT
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([override]))
        except OmegaConfBaseException as error:
            raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has no key "
                              f"{key!r}, or the value does not fit ({_reason(error)}); an option newer than "
                              f"the checkpoint is added with +{key}=...") from error
        _check_same_kind(key, stored, OmegaConf.select(cfg, key), override)
    OmegaConf.set_struct(cfg, False)
    return _unpinned_other_paint(cfg, checkpoint["mtc_config"], overrides or [])


def _unpinned_other_paint(cfg: DictConfig, stored: dict, overrides: list[str]) -> DictConfig:
    """``data.painter_source`` pins the paint of the run's own cache folder: an override naming
    another folder (Table 8's evaluation on another Painter's paint) drops the pin
    (:func:`mtc.data.painter_cache.pinned_source`), unless it is overridden too."""
    from ..data.painter_cache import pinned_source

    data = stored.get("data") or {}
    named = OmegaConf.select(cfg, "data.painter_cache_dir", default=None)
    pin = OmegaConf.select(cfg, "data.painter_source", default=None)
    if named is None or pin is None or any(o.lstrip("+").startswith("data.painter_source=") for o in overrides):
        return cfg
    with open_dict(cfg):
        cfg.data.painter_source = pinned_source(named, data.get("painter_cache_dir"), pin)
    return cfg


def _check_same_kind(key: str, stored, value, override: str) -> None:
    """The stored configuration has no schema, so an override could put any value anywhere: a
    group's settings replaced by a name (``cascade=3d``), a number by a word (``data.batch_size=abc``,
    ``nms_iou=nan``), each failing later with a message that names neither. ConfigError naming the key."""
    if value is None or stored is None or stored is _ABSENT or isinstance(stored, str):
        return  # null switches a part off (data.synthesize=null, eval.iou_thresholds=null)
    if isinstance(stored, DictConfig) and not isinstance(value, DictConfig):
        raise ConfigError(f"cannot apply override {override!r}: {key!r} is a group of the checkpoint's "
                          f"configuration (the settings its model was built with), and a group's choice "
                          f"cannot be switched at evaluation; override its keys instead ({key}.<name>=...)")
    if isinstance(stored, ListConfig) and not isinstance(value, ListConfig):
        raise ConfigError(f"cannot apply override {override!r}: {key} is a list in the checkpoint's "
                          f"configuration ({OmegaConf.to_container(stored)}), got {value!r}")
    number = (int, float)  # either way: a stage group has no schema, so 0 may stand for a float's 0.0
    if type(stored) is bool and type(value) is not bool:
        raise ConfigError(f"cannot apply override {override!r}: {key} is true or false in the checkpoint's "
                          f"configuration ({stored!r}), got {value!r}")
    if type(stored) in number and type(value) not in number:
        raise ConfigError(f"cannot apply override {override!r}: {key} is a number in the checkpoint's "
                          f"configuration ({stored!r}), got {value!r}")
    if type(value) is float and value != value:
        raise ConfigError(f"cannot apply override {override!r}: {key} must be a number, got NaN")


_ABSENT = object()


def _add_key(cfg: DictConfig, key: str, value: str, override: str) -> DictConfig:
    parent, _, leaf = key.rpartition(".")
    if OmegaConf.select(cfg, key, default=_ABSENT) is not _ABSENT:
        raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has {key!r} "
                          f"already (change it with {key}=...)")
    if parent and not isinstance(OmegaConf.select(cfg, parent, default=None), DictConfig):
        raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has no group "
                          f"{parent!r} to add {leaf!r} to")
    if not parent and leaf not in TOP_LEVEL_KEYS:
        # Nothing reads a top-level key mtc does not know: the run would be the stored one, rc 0.
        raise ConfigError(f"cannot apply override {override!r}: {leaf!r} is none of mtc's top-level keys "
                          f"({', '.join(sorted(TOP_LEVEL_KEYS))}), so nothing would read it")
    try:
        with open_dict(cfg):
            return OmegaConf.merge(cfg, OmegaConf.from_dotlist([f"{key}={value}"]))
    except OmegaConfBaseException as error:
        raise ConfigError(f"cannot apply override {override!r}: {_reason(error)}") from error


def _reason(error: OmegaConfBaseException) -> str:
    """OmegaConf's message without the full_key / object_type lines it appends (one-line errors)."""
    return str(getattr(error, "msg", error)).splitlines()[0]


def load_model(path: str | Path, overrides: list[str] | None = None):
    """(model in eval mode with the checkpoint's weights, its configuration)."""
    checkpoint = read_checkpoint(path)
    cfg = config_from_checkpoint(checkpoint, overrides)
    return model_with_weights(cfg, checkpoint["state_dict"], str(path)), cfg


def model_with_weights(cfg: DictConfig, state_dict: dict, source: str):
    """The model ``cfg`` describes (no ``<stage>.ckpt`` initialisation) holding exactly ``state_dict``,
    in eval mode; a :class:`CheckpointError` starting with ``source`` when the weights do not fit."""
    check_finite_weights(state_dict, source)
    try:
        model = build_model(cfg, load_init_weights=False)
    except ConfigError as error:  # an override a stage refuses, e.g. refiner.fusion_test=dl4
        raise ConfigError(f"{source}: cannot build its model with these settings: {error}") from error
    try:
        missing, unexpected = model.load_state_dict(state_dict, strict=False)
    except RuntimeError as error:  # a tensor of another size
        raise CheckpointError(f"{source}: weights do not fit the configured model ({error})") from error
    if missing or unexpected:
        raise CheckpointError(f"{source}: weights do not fit the configured model "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    return model.eval()


def check_finite_weights(state_dict: dict, source: str) -> None:
    """CheckpointError naming the first weight tensor with a NaN or an infinity: a diverged
    training's weights otherwise fail deep in an op ("ball_query: xyz contains NaN")."""
    broken = [key for key, tensor in state_dict.items()
              if torch.is_tensor(tensor) and tensor.is_floating_point() and not torch.isfinite(tensor).all()]
    if broken:
        raise CheckpointError(f"{source}: {len(broken)} weight tensor(s) hold NaN or infinite values, e.g. "
                              f"{broken[0]!r} (a training that diverged?)")


def load_stage_weights(stage, name: str, path: str | Path) -> None:
    """Start ``stage`` from the weights of the stage called ``name`` in an mtc checkpoint (``<stage>.ckpt``)."""
    checkpoint = read_checkpoint(path)
    prefix = f"stages.{name}."
    state = {key[len(prefix):]: value for key, value in checkpoint["state_dict"].items() if key.startswith(prefix)}
    if not state:
        stored = sorted({key.split(".")[1] for key in checkpoint["state_dict"] if key.startswith("stages.")})
        raise CheckpointError(f"{path}: has no {name!r} stage to start from (its stages: {stored})")
    check_finite_weights(state, f"{path} ({name} weights)")
    try:
        stage.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: the {name!r} weights do not fit the configured {name} ({error})") from error

"""Loading checkpoints safely: ``torch.load(weights_only=True)`` and the configuration stored inside.

A checkpoint from elsewhere cannot run code on load: only tensors and plain containers are read.
The model is rebuilt from ``checkpoint["mtc_config"]`` -- the configuration it was trained with --
never from today's defaults; overrides (``fusion.test=dl3``) apply on top of it.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from .build import ConfigError, build_model


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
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
    return checkpoint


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
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist([override]))
        except OmegaConfBaseException as error:
            raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has no key "
                              f"{key!r}, or the value does not fit ({_reason(error)}); an option newer than "
                              f"the checkpoint is added with +{key}=...") from error
    OmegaConf.set_struct(cfg, False)
    return cfg


_ABSENT = object()


def _add_key(cfg: DictConfig, key: str, value: str, override: str) -> DictConfig:
    parent, _, leaf = key.rpartition(".")
    if OmegaConf.select(cfg, key, default=_ABSENT) is not _ABSENT:
        raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has {key!r} "
                          f"already (change it with {key}=...)")
    if parent and not isinstance(OmegaConf.select(cfg, parent, default=None), DictConfig):
        raise ConfigError(f"cannot apply override {override!r}: the checkpoint's configuration has no group "
                          f"{parent!r} to add {leaf!r} to")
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


def load_stage_weights(stage, name: str, path: str | Path) -> None:
    """Start ``stage`` from the weights of the stage called ``name`` in an mtc checkpoint (``<stage>.ckpt``)."""
    checkpoint = read_checkpoint(path)
    prefix = f"stages.{name}."
    state = {key[len(prefix):]: value for key, value in checkpoint["state_dict"].items() if key.startswith(prefix)}
    if not state:
        stored = sorted({key.split(".")[1] for key in checkpoint["state_dict"] if key.startswith("stages.")})
        raise CheckpointError(f"{path}: has no {name!r} stage to start from (its stages: {stored})")
    try:
        stage.load_state_dict(state, strict=True)
    except RuntimeError as error:
        raise CheckpointError(f"{path}: the {name!r} weights do not fit the configured {name} ({error})") from error

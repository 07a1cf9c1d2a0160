"""Typed schemas under the YAML configs, so that a bad override fails in Hydra with a clear message.

``mtc-train trainer.max_epochs=ten`` must stop at composition ("Value 'ten' of type 'str' could not
be converted to Integer ... full_key: trainer.max_epochs"), not deep inside Lightning. The schemas
are *derived from the constructors' signatures* (Lightning's ``Trainer``, the DataModules), so every
argument of the code is a valid key and the schema can never drift from what it configures.
Arguments whose annotation OmegaConf cannot express (unions of objects, callables) are typed ``Any``.

They are registered in Hydra's ConfigStore by :func:`register_schemas`, which ``conf/__init__.py``
calls, and used as the first default of ``trainer/default.yaml``, ``data/*.yaml`` and ``train.yaml``.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
import typing
from dataclasses import field, make_dataclass
from pathlib import Path
from typing import Any, Optional

_PRIMITIVES = (int, float, bool, str)


def _omegaconf_type(annotation) -> Any:
    """The closest type OmegaConf can validate: a primitive, Optional[primitive], or Any."""
    if annotation is inspect.Parameter.empty:
        return Any
    if isinstance(annotation, str):
        return Any
    if annotation in _PRIMITIVES:
        return annotation
    if annotation is Path:
        return str
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        optional = len(members) < len(typing.get_args(annotation))
        # int | float (a number) validates as float; str | Path as str.
        members = [str if m is Path else m for m in members]
        if set(members) <= {int, float} and members:
            inner = float if float in members else int
        elif len(set(members)) == 1 and members[0] in _PRIMITIVES:
            inner = members[0]
        else:
            return Any
        return Optional[inner] if optional else inner
    return Any


def _resolved_hints(function) -> dict:
    """Annotations as types, also under ``from __future__ import annotations``; unresolvable ones are skipped."""
    try:
        return typing.get_type_hints(function)
    except Exception:  # a forward reference that cannot be resolved: resolve one by one
        hints = {}
        namespace = getattr(function, "__globals__", {})
        for name, annotation in getattr(function, "__annotations__", {}).items():
            try:
                hints[name] = eval(annotation, namespace) if isinstance(annotation, str) else annotation
            except Exception:
                continue
        return hints


def _default(parameter: inspect.Parameter):
    value = parameter.default
    if value is inspect.Parameter.empty:
        return dataclasses.MISSING
    if value is None or isinstance(value, _PRIMITIVES):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple, dict)):
        return field(default_factory=lambda v=value: type(v)(v) if not isinstance(v, tuple) else list(v))
    return None  # an object default (a plugin instance, ...) is not expressible: leave it unset


def schema_from_signature(name: str, target: type, extra: dict[str, tuple[Any, Any]] | None = None) -> type:
    """A dataclass with ``_target_`` and one field per constructor argument of ``target``."""
    fields = [("_target_", str, field(default=f"{target.__module__}.{target.__qualname__}"))]
    hints = _resolved_hints(target.__init__)
    for parameter in inspect.signature(target.__init__).parameters.values():
        if parameter.name == "self" or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
            continue
        kind = _omegaconf_type(hints.get(parameter.name, parameter.annotation))
        default = _default(parameter)
        if default is None and kind is not Any and typing.get_origin(kind) is not typing.Union:
            kind = Optional[kind]
        if isinstance(default, dataclasses.Field):
            fields.append((parameter.name, kind, default))
        elif default is dataclasses.MISSING:
            fields.append((parameter.name, kind, field(default="???")))
        else:
            fields.append((parameter.name, kind, field(default=default)))
    for key, (kind, default) in (extra or {}).items():
        fields.append((key, kind, field(default=default) if not isinstance(default, dataclasses.Field) else default))
    return make_dataclass(name, fields)


@dataclasses.dataclass
class EvalSchema:
    seeds: list[int] = field(default_factory=lambda: [0])
    iou_thresholds: Optional[list[float]] = None
    pictures: int = 4
    # Also evaluate the training scenes (evaluation/train_split/, the train side of Table 2's gap).
    train_split: bool = False
    # name -> override strings ("refiner.eval_points_per_roi=1024"), each evaluated on the trained
    # weights after the base evaluation (inference-time ablations: no retraining per row).
    variants: dict[str, list[str]] = field(default_factory=dict)


@dataclasses.dataclass
class VizSchema:
    num_scenes: int = 4
    # Boxes drawn: score >= this; null: each 3D stage's best-F1 score on the validation split.
    score_threshold: Optional[float] = None


@dataclasses.dataclass
class TableSchema:
    """Which row of which paper table a run is (set by the conf/experiment presets, read by reports)."""

    name: Optional[str] = None  # table1, table2, ...
    row: Optional[str] = None   # the trained model's row, e.g. 3d2d3d
    base: Optional[str] = None  # the label of the base evaluation (e.g. points_512); null: the row itself


@dataclasses.dataclass
class TrainSchema:
    """The top-level keys of conf/train.yaml; each config group's node carries its own schema (or none)."""

    data: Any = None
    cascade: Any = None
    painter: Any = None
    proposer: Any = None
    seg3dto2d: Any = None
    refiner: Any = None
    recipe: Any = None
    trainer: Any = None
    logger: Any = None
    callbacks: Any = None
    paths: Any = None
    task_name: str = "train"
    seed: int = 0
    # Deterministic mode's NaN fill of new tensors (torch.utils.deterministic.fill_uninitialized_memory).
    fill_uninitialized_memory: bool = True
    ckpt_path: Optional[str] = None
    evaluate: bool = True
    eval: EvalSchema = field(default_factory=EvalSchema)
    table: TableSchema = field(default_factory=TableSchema)
    viz: VizSchema = field(default_factory=VizSchema)
    # A painted cascade's Painter run: keys that replace the cascade run's for it (mtc.engine.pointpainting).
    painter_run: Any = field(default_factory=dict)


_REGISTERED = False


def register_schemas() -> None:
    global _REGISTERED
    if _REGISTERED:
        return
    import pytorch_lightning as pl
    from hydra.core.config_store import ConfigStore

    from ..data.datamodule import SUNRGBDDataModule

    store = ConfigStore.instance()
    store.store(name="train_schema", node=TrainSchema)
    store.store(group="trainer", name="trainer_schema", node=schema_from_signature("TrainerSchema", pl.Trainer))
    # Real data takes the DataModule's arguments only; the synthetic one adds its `synthesize` settings
    # (a `synthesize: null` reaching SUNRGBDDataModule would be an unexpected argument).
    store.store(group="data", name="data_schema", node=schema_from_signature("DataSchema", SUNRGBDDataModule))
    store.store(group="data", name="synthetic_data_schema", node=schema_from_signature(
        "SyntheticDataSchema", SUNRGBDDataModule, extra={"synthesize": (Optional[dict[str, Any]], None)}))
    _REGISTERED = True

"""Typed schemas under the YAML configs, so that a bad override fails in Hydra with a clear message.

``mtc-train trainer.max_epochs=ten`` must stop at composition ("Value 'ten' of type 'str' could not
be converted to Integer ... full_key: trainer.max_epochs"), not deep inside Lightning. The schemas
are *derived from the constructors' signatures* (Lightning's ``Trainer``, the DataModules), so every
argument of the code is a valid key and the schema can never drift from what it configures.
Arguments whose annotation OmegaConf cannot express (unions of objects, callables) are typed ``Any``.

They are registered in Hydra's ConfigStore by :func:`register_schemas`, which ``conf/__init__.py``
calls, and used as the first default of ``trainer/default.yaml``, ``data/*.yaml`` and ``train.yaml``.
The derived fields are cached as JSON (:func:`load_specs`, in :func:`cache_dir`), so that composing
-- and refusing a bad override -- does not import Lightning and torch.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import importlib.metadata
import importlib.util
import inspect
import json
import os
import sys
import types
import typing
from dataclasses import field, make_dataclass
from pathlib import Path
from typing import Any, Optional

from ..io import atomic_write_text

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


# A derived field is stored as JSON (the cache below): its OmegaConf type by name, and its default.
_TYPE_NAMES = {int: "int", float: "float", bool: "bool", str: "str"}
_TYPES_BY_NAME = {name: kind for kind, name in _TYPE_NAMES.items()}


def _default_spec(parameter: inspect.Parameter) -> dict:
    """The argument's default as JSON: {"missing": true}, {"factory": [...]} (copied for each config)
    or {"value": v}."""
    value = parameter.default
    if value is inspect.Parameter.empty:
        return {"missing": True}
    if value is None or isinstance(value, _PRIMITIVES):
        return {"value": value}
    if isinstance(value, Path):
        return {"value": str(value)}
    if isinstance(value, (list, tuple, dict)):
        try:
            json.dumps(value)
        except (TypeError, ValueError):
            return {"value": None}  # holds objects: not expressible either
        return {"factory": list(value) if isinstance(value, tuple) else value}
    return {"value": None}  # an object default (a plugin instance, ...) is not expressible: leave it unset


def signature_spec(target: type) -> dict:
    """``target``'s constructor arguments as JSON: its dotted path and, per argument, type and default."""
    hints = _resolved_hints(target.__init__)
    fields = []
    for parameter in inspect.signature(target.__init__).parameters.values():
        if parameter.name == "self" or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
            continue
        kind = _omegaconf_type(hints.get(parameter.name, parameter.annotation))
        optional = typing.get_origin(kind) is typing.Union
        inner = typing.get_args(kind)[0] if optional else kind
        default = _default_spec(parameter)
        if default.get("value", 0) is None and inner is not Any:
            optional = True
        fields.append({"name": parameter.name, "type": _TYPE_NAMES.get(inner, "any"), "optional": optional, **default})
    return {"target": f"{target.__module__}.{target.__qualname__}", "fields": fields}


def schema_from_spec(name: str, spec: dict, extra: dict[str, tuple[Any, Any]] | None = None) -> type:
    """A dataclass with ``_target_`` and one field per argument of a :func:`signature_spec`."""
    fields = [("_target_", str, field(default=spec["target"]))]
    for argument in spec["fields"]:
        kind = _TYPES_BY_NAME.get(argument["type"], Any)
        if argument["optional"] and kind is not Any:
            kind = Optional[kind]
        if argument.get("missing"):
            fields.append((argument["name"], kind, field(default="???")))
        elif "factory" in argument:
            factory = argument["factory"]
            fields.append((argument["name"], kind, field(default_factory=lambda v=factory: copy.deepcopy(v))))
        else:
            fields.append((argument["name"], kind, field(default=argument["value"])))
    for key, (kind, default) in (extra or {}).items():
        fields.append((key, kind, field(default=default) if not isinstance(default, dataclasses.Field) else default))
    return make_dataclass(name, fields)


@dataclasses.dataclass
class EvalSchema:
    seeds: list[int] = field(default_factory=lambda: [0])
    iou_thresholds: Optional[list[float]] = None
    pictures: int = 4
    # Write the first seed's boxes of every 3D stage, every scene (evaluation/detections.npz).
    detections: bool = True
    # Also evaluate the training scenes (evaluation/train_split/, the train side of Table 2's gap).
    train_split: bool = False
    # name -> override strings ("refiner.eval_points_per_roi=1024"), each evaluated on the trained
    # weights after the base evaluation (inference-time ablations: no retraining per row).
    variants: dict[str, list[str]] = field(default_factory=dict)


@dataclasses.dataclass
class VizSchema:
    num_scenes: int = 4
    ply: bool = True  # also the PLY of each figure (open3d)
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


# What a ``+key=value`` on a stored configuration may add at its top: a key newer than the checkpoint.
TOP_LEVEL_KEYS = frozenset(key.name for key in dataclasses.fields(TrainSchema))


# ---------------------------------------------------------------------------------------------------
# The cache. Deriving the schemas imports Lightning and torch (a bad override took 11-12 s to fail,
# 1.7-1.9 s without that import, on 2026-12-22's 2-core VM); composing needs neither. So the derived
# specs are kept as JSON, one file per Python environment, with a key over everything they are derived
# from: the Python, Lightning, fabric and torch versions, the source of Lightning's Trainer, and of
# this file and mtc.data (the DataModule and the defaults it imports). Any change there rebuilds the
# file; a corrupt or unreadable one is rebuilt; an unwritable cache folder only costs the import.
# ---------------------------------------------------------------------------------------------------

_CACHE_FORMAT = 1


def cache_dir() -> Path:
    """``$MTC_CACHE_DIR``, else ``$XDG_CACHE_HOME/mtc``, else ``~/.cache/mtc``."""
    if os.environ.get("MTC_CACHE_DIR"):
        return Path(os.environ["MTC_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mtc"


def _cache_key() -> str | None:
    """A digest of what the specs are derived from, read without importing it; None: no Lightning."""
    lightning = importlib.util.find_spec("pytorch_lightning")
    if lightning is None or lightning.origin is None:
        return None
    digest = hashlib.sha256(f"{_CACHE_FORMAT} {sys.version}".encode())
    for distribution in ("pytorch-lightning", "lightning-fabric", "torch"):
        try:
            digest.update(f"{distribution}={importlib.metadata.version(distribution)}".encode())
        except importlib.metadata.PackageNotFoundError:
            digest.update(f"{distribution} absent".encode())
    sources = [Path(lightning.origin).parent / "trainer" / "trainer.py", Path(__file__),
               *sorted((Path(__file__).resolve().parents[1] / "data").glob("*.py"))]
    for source in sources:
        digest.update(source.name.encode())
        digest.update(source.read_bytes() if source.is_file() else b"absent")
    return digest.hexdigest()


def _cache_file(folder: Path) -> Path:
    environment = hashlib.sha256(f"{sys.prefix} {Path(__file__).resolve()}".encode()).hexdigest()[:16]
    return folder / f"schemas-{environment}.json"


def _derive_specs() -> dict:
    import pytorch_lightning as pl

    from ..data.datamodule import SUNRGBDDataModule

    return {"trainer": signature_spec(pl.Trainer), "data": signature_spec(SUNRGBDDataModule)}


def _valid_specs(specs) -> bool:
    return isinstance(specs, dict) and all(
        isinstance(specs.get(key), dict) and isinstance(specs[key].get("target"), str)
        and isinstance(specs[key].get("fields"), list)
        and all(isinstance(f, dict) and {"name", "type", "optional"} <= f.keys()
                and any(default in f for default in ("missing", "factory", "value")) for f in specs[key]["fields"])
        for key in ("trainer", "data"))


def load_specs(folder: Path | None = None) -> dict:
    """The Trainer's and the DataModule's specs: from the cache when its key matches, else derived and cached."""
    folder = cache_dir() if folder is None else folder
    key = _cache_key()
    path = _cache_file(folder)
    if key is not None:
        try:
            cached = json.loads(path.read_text())
            if cached.get("key") == key and _valid_specs(cached.get("specs")):
                return cached["specs"]
        except (OSError, ValueError, AttributeError):
            pass  # absent, unreadable or corrupt: derive again and overwrite
    specs = _derive_specs()
    if key is not None:
        try:  # a reader running beside us sees the old file or the new one, never half of one
            atomic_write_text(path, json.dumps({"key": key, "specs": specs}, indent=1))
        except OSError:
            pass  # an unwritable cache folder: derive again next time
    return specs


_REGISTERED = False


def register_schemas() -> None:
    global _REGISTERED
    if _REGISTERED:
        return
    from hydra.core.config_store import ConfigStore

    specs = load_specs()
    store = ConfigStore.instance()
    store.store(name="train_schema", node=TrainSchema)
    store.store(group="trainer", name="trainer_schema", node=schema_from_spec("TrainerSchema", specs["trainer"]))
    # Real data takes the DataModule's arguments only; the synthetic one adds its `synthesize` settings
    # (a `synthesize: null` reaching SUNRGBDDataModule would be an unexpected argument).
    store.store(group="data", name="data_schema", node=schema_from_spec("DataSchema", specs["data"]))
    store.store(group="data", name="synthetic_data_schema", node=schema_from_spec(
        "SyntheticDataSchema", specs["data"], extra={"synthesize": (Optional[dict[str, Any]], None)}))
    _REGISTERED = True

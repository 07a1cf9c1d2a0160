"""The typed schemas under the configs (mtc.engine.schema): derived from the constructors' signatures,
cached as JSON so that composing -- and refusing a bad override -- needs neither Lightning nor torch."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
from omegaconf import OmegaConf
from omegaconf.errors import ValidationError

from mtc.engine import schema


def _fields(dataclass) -> dict:
    return {f.name: f for f in dataclasses.fields(dataclass)}


def test_the_specs_hold_every_argument_with_its_type_and_default():
    import inspect

    import pytorch_lightning as pl

    from mtc.data.datamodule import SUNRGBDDataModule

    for target in (pl.Trainer, SUNRGBDDataModule):
        spec = json.loads(json.dumps(schema.signature_spec(target)))  # what the cache stores
        arguments = [p for p in inspect.signature(target.__init__).parameters if p != "self"]
        assert [f["name"] for f in spec["fields"]] == arguments
        assert spec["target"] == f"{target.__module__}.{target.__qualname__}"
    trainer = _fields(schema.schema_from_spec("T", json.loads(json.dumps(schema.signature_spec(pl.Trainer)))))
    assert trainer["max_epochs"].type == typing.Optional[int] and trainer["max_epochs"].default is None
    assert trainer["gradient_clip_val"].type == typing.Optional[float]
    assert trainer["enable_progress_bar"].type == typing.Optional[bool]
    data = _fields(schema.schema_from_spec("D", schema.signature_spec(SUNRGBDDataModule)))
    assert data["root"].default == "???" and data["num_points"].type is int and data["num_points"].default == 20000
    assert data["augmentation"].type is typing.Any  # AugmentationConfig | dict | None: not a primitive


def test_a_schema_from_the_cache_refuses_a_wrongly_typed_value(tmp_path):
    specs = schema.load_specs(tmp_path)
    cached = json.loads(next(tmp_path.glob("schemas-*.json")).read_text())
    assert cached["specs"] == specs and cached["key"] == schema._cache_key()
    trainer = OmegaConf.structured(schema.schema_from_spec("TrainerSchema", specs["trainer"]))
    trainer.max_epochs = 3
    with pytest.raises(ValidationError, match="max_epochs"):
        trainer.max_epochs = "ten"


def test_a_stale_corrupt_or_unwritable_cache_is_derived_again(tmp_path, monkeypatch):
    derived = []
    real_derive = schema._derive_specs
    monkeypatch.setattr(schema, "_derive_specs", lambda: derived.append(1) or real_derive())
    specs = schema.load_specs(tmp_path)
    assert len(derived) == 1 and schema.load_specs(tmp_path) == specs and len(derived) == 1  # warm
    cache_file = next(tmp_path.glob("schemas-*.json"))
    no_default = {key: {**spec, "fields": [{k: v for k, v in f.items() if k not in ("missing", "factory", "value")}
                                           for f in spec["fields"]]} for key, spec in specs.items()}
    for corrupt in ("{not json", json.dumps({"key": schema._cache_key(), "specs": {"trainer": []}}), "[]",
                    json.dumps({"key": schema._cache_key(), "specs": no_default})):
        cache_file.write_text(corrupt)
        assert schema.load_specs(tmp_path) == specs
        assert json.loads(cache_file.read_text())["specs"] == specs  # rewritten whole
    # Lightning or mtc.data changed: the key differs and the specs are derived again.
    monkeypatch.setattr(schema, "_cache_key", lambda: "another environment")
    count = len(derived)
    assert schema.load_specs(tmp_path) == specs and len(derived) == count + 1
    assert json.loads(cache_file.read_text())["key"] == "another environment"
    # A cache folder that cannot be made (under a file) costs the import, nothing else.
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert schema.load_specs(blocker / "cache") == specs
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([cache_file.name, "a_file"])  # no temporary file left


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("MTC_CACHE_DIR", str(tmp_path / "explicit"))
    assert schema.cache_dir() == tmp_path / "explicit"
    monkeypatch.delenv("MTC_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert schema.cache_dir() == tmp_path / "xdg" / "mtc"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert schema.cache_dir() == Path.home() / ".cache" / "mtc"


COMPOSE = """
import sys
from hydra import compose, initialize_config_module
with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
    for override in sys.argv[1:]:  # one composition each
        try:
            compose("train", overrides=[override])
            print(override, "composed")
        except Exception as error:
            print(override, "refused:", type(error).__name__, str(error).splitlines()[0])
print("imported:", sorted(m for m in ("torch", "pytorch_lightning") if m in sys.modules))
"""


def test_a_warm_cache_refuses_a_bad_override_without_importing_torch(tmp_path):
    env = dict(os.environ, MTC_CACHE_DIR=str(tmp_path / "cache"))

    def compose(*overrides):
        result = subprocess.run([sys.executable, "-c", COMPOSE, *overrides], env=env, cwd=tmp_path,
                                capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        return result.stdout

    cold = compose("trainer.max_epochs=3")
    assert "max_epochs=3 composed" in cold and "imported: ['pytorch_lightning', 'torch']" in cold  # derived, cached
    warm = compose("trainer.max_epochs=ten", "data.num_points=many", "cascade=3d").splitlines()
    assert warm[0].startswith("trainer.max_epochs=ten refused: ") and "max_epochs" in warm[0].split("refused:")[1]
    assert warm[1].startswith("data.num_points=many refused: ") and "num_points" in warm[1].split("refused:")[1]
    assert warm[2] == "cascade=3d composed" and warm[3] == "imported: []"

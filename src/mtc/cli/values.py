"""The ``key=value`` settings of mtc-eval (``eval.*``, ``viz.*``) and mtc-paint (``paint.*``), read
in the grammar of Hydra's overrides: ``mtc-eval ... viz.score_threshold=null`` must mean what
``mtc-train viz.score_threshold=null`` means, and a list, a number or a flag be written the same
way on every command line. The rules a value must then satisfy are the typed checks the training
applies too (:mod:`mtc.engine.evaluate`).
"""

from __future__ import annotations


def split_override(override: str) -> tuple[str, str]:
    """(the key or group, the value) of a command-line override: ``+refiner.x=1`` -> ``("refiner.x", "1")``."""
    key, _, value = override.partition("=")
    return key.lstrip("+~"), value


def override_key(override: str) -> str:
    """The key (or group) a command-line override sets: ``+refiner.x=1`` -> ``refiner.x``."""
    return split_override(override)[0]


# Settings of a run that mtc-eval and mtc-paint both have no use for (the training's, Hydra's), and
# what each says of an override of one; each tool adds those it ignores for reasons of its own.
TRAINING_ONLY_SETTINGS = {
    "callbacks": "runs no Lightning Trainer",
    "hydra": "is not a Hydra application",
    "recipe": "trains nothing",
    "painter_run": "trains nothing",
    "fill_uninitialized_memory": "trains nothing",
}


def unused_setting(override: str, unused: dict[str, str]) -> str | None:
    """The entry of ``unused`` ({group or group.key: why the tool ignores it}) that ``override``
    sets, if any: by its first part (``trainer.devices=4`` -> ``trainer``) or its first two."""
    parts = override_key(override).split(".")
    return next((name for name in (parts[0], ".".join(parts[:2])) if name in unused), None)


class UsageError(ValueError):
    """A setting that cannot be used; the CLI prints the message and exits with 2."""


def parse_value(key: str, text: str):
    """``text`` as Hydra parses the override ``key=text``: ``[0,1]`` a list, ``4`` an int, ``0.5`` a
    float, ``true`` a bool, ``null`` None, anything else a string. UsageError naming the key where
    the grammar refuses it (``[0,``) or it is a sweep (``1,2``), which only ``mtc-train -m`` runs."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        override = OverridesParser.create().parse_override(f"{key}={text}")
    except HydraException as error:
        reason = str(error).splitlines()[0]
        raise UsageError(f"{key}={text}: cannot parse the value ({reason})") from None
    if override.is_sweep_override():
        raise UsageError(f"{key}={text}: one value, not a sweep")
    return override.value()


def check_flag(value, key: str) -> bool:
    """A true / false setting (``viz.ply``, ``paint.overwrite``); UsageError naming the key otherwise."""
    if not isinstance(value, bool):
        raise UsageError(f"{key} must be true or false, got {value!r}")
    return value

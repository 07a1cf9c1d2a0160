"""``mtc-paint CHECKPOINT [key=value ...]``: write a trained Painter's class probabilities to a painter cache.

PointPainting (paper §3.5): the Painter's per-scene class-probability maps of the train and val
splits go to the painter cache (:mod:`mtc.data.painter_cache`, format; :func:`mtc.engine.paint.paint`,
procedure), which a Proposer is then trained on:

    mtc-paint runs/2d/checkpoints/last.ckpt
    mtc-train cascade=3d data.painter_cache_dir=DIR data.painter_channels=11

The checkpoint may be a Painter alone (``cascade=2d``) or any cascade with a ``painter`` stage. The
model and the data are rebuilt from the configuration stored in it; ``key=value`` overrides apply
on top of it (``data.root=/elsewhere``, ``data.eval_short_side=530``), and these keys set the
painting itself:

    paint.out=DIR              the cache folder (default: <data.root>/mtc_painter/<run>_<checkpoint
                               stem>, <run> the folder holding checkpoints/, after its cascade
                               run's name for a painted cascade's own painter/)
    paint.splits=[train,val]   the splits to paint (default both)
    paint.head=dl3             dl3 | aux | dl3+aux (default: the Painter's output_head)
    paint.device=cpu|cuda      default: cuda when available
    paint.batch_size=N         scenes per forward pass (default: data.eval_batch_size); the maps do
                               not depend on it
    paint.overwrite=true       repaint scenes already in the cache (default: skip them, so an
                               interrupted painting resumes)

One process paints a folder at a time: a second mtc-paint (or a training's painting) of a folder
being painted waits for the first, naming it, then finds the folder as the first left it.

The splits, batch size and flag are written as mtc-train's overrides are (Hydra's grammar,
:mod:`mtc.cli.values`); the folder, head and device are taken as written.

Exit status: 0 done, 1 a data error (named scene and file), 2 bad arguments, an unusable
checkpoint or one without a Painter.
"""

from __future__ import annotations

import re
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

from ..checks import is_whole_number
from ..io import unwritable_folder_problem
from .values import TRAINING_ONLY_SETTINGS, UsageError, check_flag, parse_value, unused_setting

PROGRAM = "mtc-paint"
PAINT_KEYS = ("out", "splits", "head", "device", "batch_size", "overwrite")
# Groups of the stored configuration that painting does not read: set, they would change nothing.
UNUSED_SETTINGS = {
    **TRAINING_ONLY_SETTINGS,
    "trainer": "paints in one process on paint.device, without a Lightning Trainer",
    "logger": "sends nothing to a logger",
    "seed": "trains nothing and draws no random number",
    "evaluate": "evaluates nothing",
    "table": "labels no sweep table",
    "task_name": "names no run folder (paint.out is where the maps go)",
    "paths": "reads the checkpoint's resolved paths (data.root=PATH paints the data elsewhere)",
    "eval": "evaluates nothing (mtc-eval does)",
    "viz": "draws no figures (mtc-eval does)",
}


@dataclass
class PaintSettings:
    """The ``paint.*`` arguments, parsed (None: the default applies)."""

    out: Path | None = None
    splits: tuple[str, ...] = ("train", "val")
    head: str | None = None
    device: str | None = None
    batch_size: int | None = None
    overwrite: bool = False
    overrides: list[str] = field(default_factory=list)


def _setting(settings: PaintSettings, key: str, text: str) -> None:
    from ..data.sunrgbd import SPLITS
    from ..models.segmenter import PROBABILITY_SOURCES

    if key == "out":
        if not text:
            raise UsageError("paint.out must name a folder")
        settings.out = Path(text)
    elif key == "splits":
        value = parse_value(f"paint.{key}", text)
        splits = [value] if isinstance(value, str) else value
        if not isinstance(splits, list) or not splits or any(s not in SPLITS for s in splits):
            raise UsageError(f"paint.splits={text}: give a non-empty list of {list(SPLITS)}, "
                             "e.g. paint.splits=[train,val]")
        settings.splits = tuple(dict.fromkeys(splits))
    elif key == "head":
        if text not in PROBABILITY_SOURCES:
            raise UsageError(f"paint.head={text}: choose one of {list(PROBABILITY_SOURCES)}")
        settings.head = text
    elif key == "device":
        if not text:
            raise UsageError("paint.device must name a device (cpu, cuda, cuda:1)")
        settings.device = text
    elif key == "batch_size":
        value = parse_value(f"paint.{key}", text)
        if not is_whole_number(value, 1):
            raise UsageError(f"paint.batch_size={text}: must be an integer >= 1")
        settings.batch_size = value
    elif key == "overwrite":
        settings.overwrite = check_flag(parse_value(f"paint.{key}", text), f"paint.{key}")


def parse_arguments(argv: list[str]) -> tuple[Path, PaintSettings]:
    """(checkpoint, settings with the remaining ``key=value`` config overrides); UsageError if unusable."""
    checkpoint, settings = None, PaintSettings()
    for argument in argv:
        key, separator, value = argument.partition("=")
        if not separator:
            if checkpoint is not None:
                raise UsageError(f"two checkpoints given ({checkpoint}, {argument})")
            checkpoint = Path(argument)
        elif key in ("checkpoint", "ckpt_path"):
            checkpoint = Path(value)
        elif key.startswith("paint."):
            if key[len("paint."):] not in PAINT_KEYS:
                raise UsageError(f"unknown setting {key!r}; the paint settings are "
                                 f"{', '.join('paint.' + k for k in PAINT_KEYS)}")
            _setting(settings, key[len("paint."):], value)
        elif (unused := unused_setting(argument, UNUSED_SETTINGS)) is not None:
            raise UsageError(f"{argument}: {PROGRAM} {UNUSED_SETTINGS[unused]}, so this changes nothing")
        else:
            settings.overrides.append(argument)
    if checkpoint is None:
        raise UsageError(f"give a checkpoint: {PROGRAM} path/to/last.ckpt [paint.out=DIR] [key=value ...]")
    return checkpoint, settings


def override_argument(key: str, value: str | int) -> str:
    """``key=value`` as one shell word that Hydra parses back to ``value`` (a string quoted for
    Hydra where its grammar would refuse or retype it, e.g. a path with ``=``)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    argument = f"{key}={value}"
    try:
        plain = OverridesParser.create().parse_override(argument).value() == value
    except Exception:  # Hydra's grammar refuses it unquoted
        plain = False
    if not plain:
        # Hydra's quoted strings: escape the quotes, and double the backslashes before a quote or the end.
        text = re.sub(r"(\\*)('|$)", lambda m: 2 * m.group(1) + ("\\'" if m.group(2) else ""), str(value))
        argument = f"{key}='{text}'"
    return shlex.quote(argument)


def main(argv: list[str] | None = None) -> int:
    arguments = sys.argv[1:] if argv is None else argv
    if any(argument in ("-h", "--help") for argument in arguments):
        print(__doc__)
        return 0
    try:
        checkpoint, settings = parse_arguments(arguments)
    except UsageError as error:
        print(f"{PROGRAM}: error: {error}", file=sys.stderr)
        return 2

    from ..data.errors import DataError
    from ..engine.build import ConfigError, build_datamodule
    from ..engine.checkpoint import CheckpointError, load_model
    from ..engine.logging import quiet_library_notices
    from ..engine.machine import checked_device
    from ..engine.paint import checkpoint_source, default_output_dir, find_painter, paint

    quiet_library_notices()

    try:
        model, cfg = load_model(checkpoint, settings.overrides)
    except (CheckpointError, ConfigError) as error:
        print(f"{PROGRAM}: error: {error}", file=sys.stderr)
        return 2
    try:
        painter = find_painter(model)
    except ValueError as error:
        # A painted cascade's Painter is a run of its own, beside the cascade's checkpoints.
        own = Path(checkpoint).resolve().parent.parent / "painter" / "checkpoints" / "last.ckpt"
        hint = f"; this run's Painter is {own}" if own.is_file() else ""
        print(f"{PROGRAM}: error: {checkpoint}: {error}{hint}", file=sys.stderr)
        return 2
    data_root = cfg.get("data", {}).get("root")
    if settings.out is None and not data_root:
        print(f"{PROGRAM}: error: the configuration has no data.root; give paint.out=DIR", file=sys.stderr)
        return 2
    out = settings.out if settings.out is not None else default_output_dir(data_root, checkpoint)
    problem = unwritable_folder_problem(out)
    if problem:  # before the data is read (onto a file it was a DataError, exit 1, or a traceback below one)
        print(f"{PROGRAM}: error: paint.out={out}: {problem}", file=sys.stderr)
        return 2
    head = settings.head or painter.output_head
    try:  # before the output folder is made
        device = checked_device(settings.device)
    except ValueError as error:
        print(f"{PROGRAM}: error: paint.device={settings.device}: {error}", file=sys.stderr)
        return 2
    if cfg.get("data", {}).get("held_out_fold") is not None:
        # A cross-fitting Painter's checkpoint: its run trained without one fold, and painting is of
        # every scene (the fold it never saw included), not of the scenes it trained on.
        from omegaconf import open_dict

        with open_dict(cfg):
            cfg.data.held_out_fold = None
    try:
        datamodule = build_datamodule(cfg)
        datamodule.prepare_data()
        report = paint(painter, datamodule, out, splits=settings.splits, device=device, head=head,
                       batch_size=settings.batch_size, overwrite=settings.overwrite,
                       source=checkpoint_source(checkpoint, head))
    except DataError as error:
        print(f"{PROGRAM}: error: {error}", file=sys.stderr)
        return 1
    except ValueError as error:  # a setting the data module or the painting refuses (ConfigError too)
        print(f"{PROGRAM}: error: {error}", file=sys.stderr)
        return 2
    print("\n".join(report.lines()))
    print("train on the painted points with:\n  "
          + " ".join([override_argument("data.painter_cache_dir", str(out)),
                      override_argument("data.painter_channels", report.num_channels)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

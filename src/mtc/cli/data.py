"""``mtc-data``: prepare, check and look at SUN RGB-D (or synthetic) data.

    mtc-data convert SUNRGBD_DIR OUT [--workers N] [--force]
    mtc-data cache ROOT [--cache-dir DIR] [--workers N]
    mtc-data check ROOT [--label-version v2|v1] [--workers N] [--no-cache] [--cache-dir DIR] [--painted DIR]
    mtc-data preview ROOT ID --out FILE.png
    mtc-data synth OUT --train N --val M --seed S [--height H --width W] [--reuse | --overwrite]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..data.errors import DataError
from ..io import unwritable_folder_problem


def _positive(text: str) -> int:
    """--workers: a count of processes, 1 or more (argparse names the option when this raises)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {value}")
    return value


def _check_writable(what: str, folder: Path, may_only_read: bool = False) -> None:
    """ValueError naming ``what`` where ``folder`` could not be created and written: before any
    work, and in words (``[Errno 20] Not a directory: '.../points/000001.source.json'`` after it).
    ``may_only_read``: the command may find everything there already (``synth --reuse``, ``cache``
    without ``--force``), so an existing folder passes, read-only or not; what it then writes, if
    anything, says its own error."""
    if may_only_read and folder.is_dir():
        return
    problem = unwritable_folder_problem(folder)
    if problem:
        raise ValueError(f"{what} {folder}: {problem}")


def _add_root(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("root", type=Path, help="the sunrgbd_trainval folder")
    parser.add_argument("--label-version", default="v2", choices=["v2", "v1"])
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="point-cloud cache folder (default ROOT/mtc_cache)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mtc-data", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    convert = commands.add_parser(
        "convert", help="the official SUN RGB-D release -> the sunrgbd_trainval layout (VoteNet's MATLAB "
                        "extraction, in Python; see docs/sunrgbd.md)")
    convert.add_argument("release", type=Path, metavar="SUNRGBD_DIR",
                         help="the folder holding SUNRGBD/, SUNRGBDMeta3DBB_v2.mat, SUNRGBDMeta2DBB_v2.mat and "
                              "SUNRGBDtoolbox/ (MMDetection3D's OFFICIAL_SUNRGBD)")
    convert.add_argument("out", type=Path, metavar="OUT", help="the sunrgbd_trainval folder to write")
    convert.add_argument("--workers", type=_positive, default=None, help="processes (default: all cores)")
    convert.add_argument("--force", action="store_true", help="reconvert scenes that are already converted")

    cache = commands.add_parser("cache", help="convert every scene's depth .mat to a fast .npy cache")
    _add_root(cache)
    cache.add_argument("--workers", type=_positive, default=None, help="processes (default: all cores)")
    cache.add_argument("--force", action="store_true", help="rewrite files that are already cached")

    check = commands.add_parser("check", help="validate every scene and print a summary")
    _add_root(check)
    check.add_argument("--workers", type=_positive, default=None, help="processes (default: all cores)")
    check.add_argument("--no-cache", action="store_true", help="read every depth .mat even where the cache has the scene (a cached scene is checked from the cache, as training reads it)")
    check.add_argument("--painted", type=Path, default=None, metavar="DIR",
                       help="also check this painter cache (mtc-paint's paint.out, data.painter_cache_dir): every "
                            "scene's map present, readable and predicted from the scene's image")

    preview = commands.add_parser("preview", help="image | 2D GT mask | projected 3D GT boxes as one PNG")
    _add_root(preview)
    preview.add_argument("scene_id", help="scene number, e.g. 1 or 000001")
    preview.add_argument("--out", type=Path, required=True, help="PNG file to write")

    synth = commands.add_parser("synth", help="write a procedural synthetic dataset in the same layout")
    synth.add_argument("out", type=Path, help="folder to create (its sunrgbd_trainval layout)")
    synth.add_argument("--train", type=int, required=True, help="number of training scenes")
    synth.add_argument("--val", type=int, required=True, help="number of validation scenes")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--height", type=int, default=240)
    synth.add_argument("--width", type=int, default=320)
    synth.add_argument("--workers", type=_positive, default=1)
    synth.add_argument("--overwrite", action="store_true", help="replace an existing dataset at OUT")
    synth.add_argument("--reuse", action="store_true",
                       help="keep a dataset at OUT made with these settings by this generator (what mtc-train "
                            "does on first use); one of an older generator is made afresh, other settings refused")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "convert":
            from ..data.convert_official import run_conversion

            _check_writable("OUT", args.out)
            return run_conversion(args.release, args.out, args.workers, args.force)
        if args.command == "cache":
            from ..data.tools import cache_dataset

            if args.cache_dir or args.root.is_dir():  # a root that is not there is named by the cache itself
                _check_writable("--cache-dir" if args.cache_dir else "the cache folder",
                                args.cache_dir or args.root / "mtc_cache", may_only_read=not args.force)
            return cache_dataset(args.root, args.cache_dir, args.label_version, args.workers, args.force)
        if args.command == "check":
            from ..data.tools import check_dataset

            return check_dataset(args.root, args.cache_dir, args.label_version, args.workers,
                                 use_cache=not args.no_cache, painter_cache_dir=args.painted)
        if args.command == "preview":
            from ..data.tools import preview_scene

            _check_writable("--out's folder", args.out.parent)
            return preview_scene(args.root, args.scene_id, args.out, args.cache_dir, args.label_version)
        if args.command == "synth":
            from ..data.synth import generate_dataset
            from ..data.synth.writer import ensure_dataset

            _check_writable("OUT", args.out, may_only_read=args.reuse)
            if args.reuse and args.overwrite:
                raise ValueError("--reuse and --overwrite exclude each other")
            for option, count in (("--train", args.train), ("--val", args.val)):
                if count < 1:  # the writer's words would be its argument's, num_train / num_val
                    raise ValueError(f"{option} must be at least 1 (scenes in the split), got {count}")
            if args.reuse:
                outcome = ensure_dataset(args.out, args.train, args.val, args.seed, height=args.height,
                                         width=args.width, num_workers=args.workers)
                print(f"{args.out}: {outcome} ({args.train} train + {args.val} val synthetic scenes, seed {args.seed})")
                return 0
            summary = generate_dataset(args.out, args.train, args.val, args.seed, height=args.height,
                                       width=args.width, num_workers=args.workers, overwrite=args.overwrite)
            print(f"wrote {args.train} train + {args.val} val synthetic scenes to {args.out}")
            if isinstance(summary, dict):
                for key, value in summary.items():
                    print(f"  {key}: {value}")
            return 0
    except (DataError, OSError, ValueError) as error:  # OSError: FileExistsError, an unwritable folder, ...
        print(f"mtc-data {args.command}: error: {error}", file=sys.stderr)
        return 2
    raise AssertionError(f"unhandled command {args.command}")


if __name__ == "__main__":
    sys.exit(main())

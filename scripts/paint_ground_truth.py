"""Paint with the ground truth: a painter cache whose maps are each scene's projected 2D ground-truth
mask, one-hot (:class:`mtc.engine.paint.GroundTruthPainter`). It is the paint a perfect Painter would
give, so a Proposer trained on it shows how far PointPainting can go; docs/results.md's paint-quality
rows use it:

    python scripts/paint_ground_truth.py data/synthetic/sunrgbd_trainval
    mtc-train cascade=3d data.painter_cache_dir=data/synthetic/sunrgbd_trainval/mtc_painter/ground_truth \\
        data.painter_channels=11

Both splits are painted (the val split too: this is an upper bound, not a detector). An
interrupted painting resumes; a folder that another source painted is refused (``--overwrite``
repaints it). The maps follow the labels, which the cache's per-map file digests (image, depth,
calibration) do not cover, so the source names the label version and a digest of the painted
scenes' label files: after a relabelling, or with ``--label-version v1`` into a v2 folder, the old
masks are refused instead of kept.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from mtc.data.cache import file_digest
from mtc.data.datamodule import SUNRGBDDataModule
from mtc.data.errors import DataError
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.engine.paint import DEFAULT_CACHE_FOLDER, DEFAULT_SPLITS, GroundTruthPainter, paint

SOURCE = "ground truth: the projected 2D masks, one-hot (scripts/paint_ground_truth.py)"


def labels_digest(root: Path, label_version: str, splits: list[str]) -> str:
    """SHA-1 over the painted scenes' ids and their label files' SHA-1s (a missing file counts as
    such; the painting names it)."""
    reader = SUNRGBDReader(root, label_version)
    digest = hashlib.sha1()
    for split in splits:
        for scene_id in reader.scene_ids(split):
            path = reader.label_path(scene_id)
            digest.update(f"{split} {scene_id} {file_digest(path) if path.is_file() else 'missing'}\n".encode())
    return digest.hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root", type=Path, help="a dataset in the sunrgbd_trainval layout")
    parser.add_argument("--out", type=Path, help=f"the cache folder (default: ROOT/{DEFAULT_CACHE_FOLDER}/ground_truth)")
    parser.add_argument("--splits", nargs="+", default=list(DEFAULT_SPLITS))
    parser.add_argument("--label-version", default="v2", help="the box labels the masks are projected from")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--overwrite", action="store_true", help="repaint a folder another source painted")
    args = parser.parse_args(argv)
    out = args.out or args.root / DEFAULT_CACHE_FOLDER / "ground_truth"
    # At native size (no eval_short_side): the masks are painted exactly as labelled.
    datamodule = SUNRGBDDataModule(args.root, label_version=args.label_version, num_workers=args.workers,
                                   pin_memory=False)
    try:
        datamodule.prepare_data()
        source = f"{SOURCE}, labels {args.label_version} sha1 {labels_digest(args.root, args.label_version, args.splits)}"
        report = paint(GroundTruthPainter(), datamodule, out, splits=args.splits, source=source,
                       overwrite=args.overwrite, progress=False)
    except (DataError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print("\n".join(report.lines()))
    print(f"train on it: mtc-train cascade=3d data.painter_cache_dir={out.resolve()} data.painter_channels={report.num_channels}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

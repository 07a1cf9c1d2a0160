"""Painting: write a 2D stage's class probabilities of every scene into the painter cache.

PointPainting (paper §3.5, supplement): the Painter's per-scene class-probability maps are
written, for the train *and* the val split, to the cache that
:class:`~mtc.data.datamodule.SUNRGBDDataModule` reads (``painter_cache_dir``), so the Proposer is
then trained and evaluated on painted points. Format: :mod:`mtc.data.painter_cache` (maps at the
scene's native resolution, stored downsampled x4 as uint8).

Per scene:

1. the **unaugmented** sample of its split -- the datamodule's evaluation-mode dataset, for the
   train split too (no flip / rotation / random resize / photometric distortion), resized to
   ``eval_short_side`` when the configuration sets one;
2. the stage in eval mode under ``torch.no_grad()``; its probabilities ``(B, C, H, W)`` over the
   padded batch, cropped to the scene's unpadded ``image_size``;
3. resized to the scene's native ``(H, W)`` bilinearly with the pixel-centre convention of
   :class:`mtc.data.transforms.ImageResize` (``F.interpolate(align_corners=False)``, which equals
   ``cv2.INTER_LINEAR`` -- checked in tests/test_paint.py), then written by
   :class:`~mtc.data.painter_cache.PainterCacheWriter` (atomically, one file per scene).

Independent of the batch size. A 2D network's output depends on the padding around the image
(zero input there, and DeepLab's ASPP image pooling averages over the whole padded map), so the
scenes of one loaded batch are grouped by their *own* padded size and each group runs as its own
batch: every scene is padded exactly as it would be alone. With BatchNorm in eval mode nothing else
mixes the scenes of a batch, so the maps match a batch-size-1 painting within float rounding.

Resuming. A scene whose map is already in the cache is skipped unless ``overwrite`` (the writer's
atomic renames guarantee a present file is complete), so an interrupted painting resumes; a map
predicted from another image, depth or calibration file than the scene's (a recorded SHA-1 differs)
is painted again. A cache
written with other channels, names, dtype or downsampling is refused (DataError naming its
meta.json); so is one written by another ``source`` (another checkpoint or head), unless
``overwrite`` -- a folder never silently mixes two networks' maps.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
import time
import warnings
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from ..checks import whole_number
from ..data import batch as keys
from ..data.classes import SEG_CLASS_NAMES
from ..data.collate import DEFAULT_PAD_MULTIPLE, SAMPLE_IMAGE_RGB, padded_size
from ..data.errors import DataError, first_few
from ..data.painter_cache import META_FILE, PainterCacheWriter, painting_lock, read_meta
from ..data.sunrgbd import SPLITS, PainterInputs, scene_file_name
from ..data.transforms import DEFAULT_MAX_DEPTH
from .evaluate import move_batch

PAINTER_STAGE = "painter"
DEFAULT_CACHE_FOLDER = "mtc_painter"
_HASH_CHUNK = 1 << 20

DEFAULT_SPLITS = ("train", "val")


@dataclass
class SplitPaintReport:
    """What painting one split did."""

    split: str
    scenes: int = 0       # scenes in the split
    written: int = 0
    skipped: int = 0      # already in the cache (or painted earlier in this run: a scene in two splits)
    seconds: float = 0.0


@dataclass
class PaintReport:
    """The outcome of :func:`paint`: per split, the scenes written and skipped, and the time taken."""

    cache_dir: Path
    channel_names: tuple[str, ...]
    splits: dict[str, SplitPaintReport] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def num_channels(self) -> int:
        return len(self.channel_names)

    @property
    def written(self) -> int:
        return sum(report.written for report in self.splits.values())

    @property
    def skipped(self) -> int:
        return sum(report.skipped for report in self.splits.values())

    def lines(self) -> list[str]:
        """The report as text, one line per split and a total."""
        out = [f"painter cache {self.cache_dir} ({self.num_channels} channels)"]
        for report in self.splits.values():
            rate = f", {report.seconds / report.written:.3f} s/scene" if report.written else ""
            out.append(f"  {report.split:>5}: {report.written} written, {report.skipped} skipped of "
                       f"{report.scenes} scenes in {report.seconds:.1f} s{rate}")
        out.append(f"  total: {self.written} written, {self.skipped} skipped in {self.seconds:.1f} s")
        return out


# -- loading: unaugmented samples, grouped by padded size ---------------------------------------------
class _NativeSizeSamples(Dataset):
    """``(sample, native (H, W), PainterInputs)`` of the chosen scenes of a dataset: the sample may be
    resized (``eval_short_side``) and the map must go back to the native size and record its files,
    which only the dataset's :class:`~mtc.data.dataset.PreparedSample` knows without reading them
    again."""

    def __init__(self, dataset, indices: Sequence[int]):
        self.dataset = dataset
        self.indices = list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, position: int) -> tuple[dict, tuple[int, int], PainterInputs]:
        prepared = self.dataset.prepare(self.indices[position])
        return prepared.sample, tuple(int(v) for v in prepared.resize.source_hw), prepared.scene.painter_inputs


class _PaddedSizeGroups:
    """DataLoader ``collate_fn``: a list of ``(batch, native sizes, PainterInputs)``, one per distinct
    padded image size among the samples (first-appearance order), each collated by the datamodule's
    collator so every scene gets exactly the padding it would get alone (see the module docstring)."""

    def __init__(self, collate):
        self.collate = collate
        self.pad_multiple = int(getattr(collate, "pad_multiple", 1))

    def __call__(self, items: Sequence[tuple[dict, tuple[int, int], PainterInputs]]
                 ) -> list[tuple[dict, list[tuple[int, int]], list[PainterInputs]]]:
        groups: dict[tuple[int, int], list[tuple[dict, tuple[int, int], PainterInputs]]] = {}
        for item in items:
            height, width = item[0][SAMPLE_IMAGE_RGB].shape[:2]
            size = (padded_size(height, self.pad_multiple), padded_size(width, self.pad_multiple))
            groups.setdefault(size, []).append(item)
        return [(self.collate([sample for sample, _, _ in group]), [hw for _, hw, _ in group],
                 [inputs for _, _, inputs in group]) for group in groups.values()]


def evaluation_dataset(datamodule, split: str):
    """The datamodule's unaugmented dataset of ``split`` (train included), reading no painter cache.

    The points are not painted: a 2D stage does not read them, and the cache the configuration names
    may be the very one being written, still without the scenes not painted yet.
    """
    if not hasattr(datamodule, "evaluation_dataset"):
        raise TypeError(f"paint needs a datamodule with evaluation_dataset(split) (a SUNRGBDDataModule), got "
                        f"{type(datamodule).__name__}")
    dataset = datamodule.evaluation_dataset(split, painted=False)
    return dataset


# -- checks -----------------------------------------------------------------------------------------
def _checked_splits(splits: Sequence[str] | str) -> tuple[str, ...]:
    chosen = (splits,) if isinstance(splits, str) else tuple(str(s) for s in splits)
    if not chosen:
        raise ValueError(f"splits must name at least one of {SPLITS}, got none")
    unknown = [s for s in chosen if s not in SPLITS]
    if unknown:
        raise ValueError(f"splits: unknown split(s) {unknown}; choose from {list(SPLITS)}")
    return tuple(dict.fromkeys(chosen))


def _checked_scene_ids(scene_ids: Collection[str] | None, datasets: dict) -> set[str] | None:
    if scene_ids is None:
        return None
    try:
        wanted = {scene_file_name(scene_id) for scene_id in scene_ids}
    except ValueError as error:
        raise ValueError(f"scene_ids: scene ids are integers (SUN RGB-D's numbering): {error}") from error
    missing = sorted(wanted.difference(*(dataset.scene_ids for dataset in datasets.values())))
    if missing:
        raise ValueError(f"scene_ids: {len(missing)} scene(s) in none of the splits {list(datasets)}: "
                         f"{first_few(missing)}")
    return wanted


@contextlib.contextmanager
def _open_writer(cache_dir: Path, class_names: tuple[str, ...], source: str, overwrite: bool):
    """The cache's writer, with the folder's painting lock held until the ``with`` block ends."""
    if cache_dir.exists() and not cache_dir.is_dir():
        raise DataError("the painter cache path exists but is not a folder", path=cache_dir)
    # The writer refuses a cache of another format (channels, names, dtype, downsampling) first.
    writer = PainterCacheWriter(cache_dir, len(class_names), list(class_names), source=source)
    with painting_lock(cache_dir):
        # Read under the lock: a painter that held it may have repainted the folder since.
        writer.existing_source = str(read_meta(cache_dir).get("source", ""))
        _take_over_other_source(writer, cache_dir, source, overwrite)
        yield writer


def _take_over_other_source(writer: PainterCacheWriter, cache_dir: Path, source: str, overwrite: bool) -> None:
    previous = writer.existing_source
    if previous and source and previous != source:
        message = (f"the cache was painted by {previous!r}, not by {source!r}: its maps would mix two "
                   f"networks' predictions")
        if not overwrite:
            raise DataError(f"{message}; paint into another folder, or repaint it with paint.overwrite=true "
                            "(mtc-paint) or delete it", path=cache_dir / META_FILE)
        # Every old map goes, those of splits not repainted now too, and meta.json names the new
        # source: a folder holds one network's maps (it kept the old source, and mixed both).
        removed = writer.clear()
        warnings.warn(f"{cache_dir}: {message}; removed its {removed} maps, repainting the chosen splits",
                      stacklevel=5)


def _scene_probabilities(probs: torch.Tensor, image_hw: tuple[int, int], native_hw: tuple[int, int]) -> np.ndarray:
    """(C, Hpad, Wpad) of one scene -> (C, H, W) float32 at native size: crop to the unpadded image,
    then bilinear with pixel centres (u' = (u + 0.5) s - 0.5, as ImageResize / cv2.INTER_LINEAR)."""
    cropped = probs[None, :, :image_hw[0], :image_hw[1]].float()
    if tuple(image_hw) != tuple(native_hw):
        cropped = F.interpolate(cropped, size=tuple(native_hw), mode="bilinear", align_corners=False)
    return cropped[0].cpu().numpy()


def _check_probabilities(probs, batch: dict, num_channels: int) -> None:
    expected = (len(batch[keys.SCENE_ID]), num_channels, *batch[keys.IMAGE].shape[-2:])
    if not isinstance(probs, torch.Tensor) or tuple(probs.shape) != expected:
        shape = tuple(probs.shape) if isinstance(probs, torch.Tensor) else type(probs).__name__
        raise ValueError(f"the stage's probabilities must be (B, C, H, W) = {expected} over the padded batch "
                         f"image (C = len(stage.class_names)), got {shape} for scenes {batch[keys.SCENE_ID]}")


class GroundTruthPainter(torch.nn.Module):
    """A stand-in Painter whose probabilities are the scene's projected 2D ground truth, one-hot;
    pixels the ground truth leaves unlabelled (no point, or points of two boxes) get the uniform
    distribution. The paint a perfect Painter would give: the upper bound of what PointPainting can
    hand a Proposer, for ablations (``scripts/paint_ground_truth.py``). Not a model to deploy -- it
    reads the labels."""

    class_names = SEG_CLASS_NAMES
    output_head = "ground truth"

    def forward(self, batch: dict) -> dict:
        return {}

    def probabilities(self, batch: dict, head: str | None = None) -> torch.Tensor:
        labels = batch[keys.SEG_GT]
        classes = len(self.class_names)
        # label -> its one-hot row; anything else (SEG_IGNORE) -> the uniform row
        lookup = torch.full((256, classes), 1.0 / classes, device=labels.device)
        lookup[:classes] = torch.eye(classes, device=labels.device)
        return lookup[labels.long().clamp(0, 255)].permute(0, 3, 1, 2)


# -- painting -----------------------------------------------------------------------------------------
def _already_painted(writer: PainterCacheWriter, dataset, scene_id: str) -> bool:
    """The cache holds the scene's map, of the scene's files as they are now (they are read only
    where a map exists: a fresh painting reads none twice)."""
    if not writer.path(scene_id).is_file():
        return False
    try:
        inputs = dataset.reader.painter_inputs(scene_id)
    except (DataError, OSError):
        return False  # unreadable: the painting itself names the file
    return writer.holds(scene_id, inputs)


def _paint_split(stage, dataset, writer: PainterCacheWriter, datamodule, device: torch.device, head: str | None,
                 batch_size: int, overwrite: bool, done: set[str], progress,
                 wanted: set[str] | None = None) -> SplitPaintReport:
    start = time.perf_counter()
    chosen = [index for index, scene_id in enumerate(dataset.scene_ids) if wanted is None or scene_id in wanted]
    report = SplitPaintReport(dataset.split, scenes=len(chosen))
    todo = [index for index in chosen if dataset.scene_ids[index] not in done
            and (overwrite or not _already_painted(writer, dataset, dataset.scene_ids[index]))]
    report.skipped = report.scenes - len(todo)
    task = progress.add_task(f"painting {dataset.split}", total=len(todo)) if progress is not None else None
    if todo:
        workers = int(getattr(datamodule, "num_workers", 0))
        loader = DataLoader(_NativeSizeSamples(dataset, todo), batch_size=batch_size, shuffle=False,
                            num_workers=workers, collate_fn=_PaddedSizeGroups(datamodule.collate),
                            pin_memory=device.type == "cuda")
        for groups in loader:
            for batch, native_sizes, painter_inputs in groups:
                batch = move_batch(batch, device)
                probs = stage.probabilities({**batch, **stage(batch)}, head)
                _check_probabilities(probs, batch, writer.meta["num_channels"])
                image_sizes = batch[keys.IMAGE_SIZE].tolist()
                for i, scene_id in enumerate(batch[keys.SCENE_ID]):
                    writer.write(scene_id, _scene_probabilities(probs[i], image_sizes[i], native_sizes[i]),
                                 painter_inputs[i])
                    done.add(scene_id)
                    report.written += 1
                if task is not None:
                    progress.advance(task, len(native_sizes))
    report.seconds = time.perf_counter() - start
    return report


def paint(stage, datamodule, cache_dir: str | Path, splits: Sequence[str] | str = DEFAULT_SPLITS,
          device: str | torch.device = "cpu", head: str | None = None, batch_size: int | None = None,
          overwrite: bool = False, progress: bool = True, source: str | None = None,
          scene_ids: Collection[str] | None = None) -> PaintReport:
    """Write ``stage``'s class probabilities of every scene of ``splits`` into the painter cache ``cache_dir``.

    Args:
        stage: a 2D stage (:class:`~mtc.models.painter.Painter`): ``stage(batch)`` returns the keys it
            adds, ``stage.probabilities(batch_with_those_keys, head)`` gives (B, C, H, W) over the
            padded image, ``stage.class_names`` the C channel names. Run in eval mode under
            ``torch.no_grad()`` (its train/eval mode is restored afterwards; it stays on ``device``).
        datamodule: a :class:`~mtc.data.datamodule.SUNRGBDDataModule`; its unaugmented datasets,
            collator, ``num_workers`` and ``eval_batch_size`` are used.
        cache_dir: the painter cache folder (created).
        splits: ``"train"`` and / or ``"val"``.
        device: where the stage runs.
        head: the stage's probability source (``dl3``, ``aux``, ``dl3+aux``); None: its ``output_head``.
        batch_size: scenes per forward pass (default: the datamodule's ``eval_batch_size``); the maps
            do not depend on it (module docstring).
        overwrite: repaint scenes already in the cache.
        progress: show a progress bar (rich, on stderr).
        source: what meta.json records as the producer (default: the stage's class and head),
            followed by the painting resolution (``at short side 480`` / ``at native size``).
        scene_ids: paint only these scenes of ``splits`` (None: all of them); every one must be in
            one of the splits (a fold of the train split, for cross-fitted painting).

    Returns:
        :class:`PaintReport`. Raises DataError for a cache of another format or source (naming its
        meta.json) and for unreadable scenes (naming scene and file), ValueError for bad arguments.
    """
    chosen = _checked_splits(splits)
    class_names = tuple(str(name) for name in stage.class_names)
    if not class_names:
        raise ValueError("the stage has no class_names: the painter cache needs one name per channel")
    batch_size = whole_number(batch_size if batch_size is not None else getattr(datamodule, "eval_batch_size", 1),
                              "batch_size", 1)
    device = torch.device(device)
    cache_dir = Path(cache_dir)
    if source is None:
        source = f"{type(stage).__name__} head={head or getattr(stage, 'output_head', 'default')}"
    # The resolution is part of the producer: mtc-train's painting (the cascade's data settings) and
    # mtc-paint's (the checkpoint's) shared a folder, and maps of two sizes mixed in it unnoticed.
    short_side = getattr(datamodule, "eval_short_side", None)
    source = f"{source} {f'at short side {short_side}' if short_side else 'at native size'}"
    # So do the depth channel's scale and the padding the network sees, where set to other than their
    # defaults (unwritten at the defaults, so that the caches painted before keep their source).
    max_depth = getattr(datamodule, "max_depth", DEFAULT_MAX_DEPTH)
    pad_multiple = getattr(getattr(datamodule, "collate", None), "pad_multiple", DEFAULT_PAD_MULTIPLE)
    if max_depth != DEFAULT_MAX_DEPTH:
        source += f", depth scaled to {max_depth:g} m"
    if pad_multiple != DEFAULT_PAD_MULTIPLE:
        source += f", padded to multiples of {pad_multiple}"
    datasets = {split: evaluation_dataset(datamodule, split) for split in chosen}  # fail before writing anything
    wanted = _checked_scene_ids(scene_ids, datasets)
    report = PaintReport(cache_dir=cache_dir, channel_names=class_names)
    start = time.perf_counter()
    was_training = bool(getattr(stage, "training", False))
    done: set[str] = set()
    bar = _progress_bar() if progress else None
    with _open_writer(cache_dir, class_names, source, overwrite) as writer:
        if hasattr(stage, "to"):
            stage.to(device)
        if hasattr(stage, "eval"):
            stage.eval()
        try:
            with torch.no_grad(), (bar if bar is not None else contextlib.nullcontext()):
                for split, dataset in datasets.items():
                    report.splits[split] = _paint_split(stage, dataset, writer, datamodule, device, head,
                                                        batch_size, overwrite, done, bar, wanted)
        finally:
            if was_training and hasattr(stage, "train"):
                stage.train()
    report.seconds = time.perf_counter() - start
    return report


def _progress_bar():
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=Console(stderr=True))


def find_painter(model):
    """The Painter of a model: the model itself, or the ``painter`` entry of a cascade's ``stages``.
    ValueError when there is none."""
    from ..models.painter import Painter

    if isinstance(model, Painter):
        return model
    stages = getattr(model, "stages", None)
    if stages is not None and PAINTER_STAGE in stages:
        return stages[PAINTER_STAGE]
    names = list(stages.keys()) if stages is not None else []
    raise ValueError(f"the model has no Painter stage (a {type(model).__name__}"
                     + (f" with stages {names}" if stages is not None else "")
                     + "): paint with a checkpoint of cascade=2d, or of a cascade that lists 'painter'")


def default_output_dir(data_root: str | Path, checkpoint: Path) -> Path:
    """``<data root>/mtc_painter/<run>_<checkpoint stem>``: ``<run>`` is the folder that holds
    ``checkpoints/`` (else the checkpoint's folder); characters other than letters, digits and
    ``._-`` become ``-`` so the path is a plain Hydra override value (``=`` is not).

    A painted cascade's own Painter runs (``<cascade run>/painter/``, ``<cascade
    run>/painter_folds/fold<k>/``) are named alike in every cascade run, so their ``<run>`` starts
    from the cascade run's folder (``2026-12-22_06-39-49_painter``): two `make train` Painters
    reused with ``painter.ckpt=`` then paint into two folders, not into one that refuses the second."""
    from .pointpainting import CROSS_FIT_RUNS, FOLD_RUN_PREFIX, PAINTER_RUN

    path = checkpoint.resolve()
    run_dir = path.parent.parent if path.parent.name == "checkpoints" else path.parent
    names = [run_dir.name]
    nested = re.compile(rf"{re.escape(PAINTER_RUN)}|{re.escape(CROSS_FIT_RUNS)}|{re.escape(FOLD_RUN_PREFIX)}\d+")
    while nested.fullmatch(names[0]) and run_dir.parent != run_dir:
        run_dir = run_dir.parent
        names.insert(0, run_dir.name)
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", "_".join([*names, path.stem])).strip("-") or "painter"
    return Path(data_root) / DEFAULT_CACHE_FOLDER / name


def checkpoint_source(checkpoint: Path, head: str) -> str:
    """What meta.json records as the producer: the checkpoint's name, content digest and head.
    The digest, not the path, so a moved checkpoint still resumes its cache."""
    digest = hashlib.sha256()
    with open(checkpoint, "rb") as stream:
        for chunk in iter(lambda: stream.read(_HASH_CHUNK), b""):
            digest.update(chunk)
    return f"mtc-paint {checkpoint.name} sha256:{digest.hexdigest()[:16]} head={head}"

"""``SUNRGBDDataset``: one SUN RGB-D scene in, one sample dictionary out.

Per scene (paper supplement; VoteNet / ImVoteNet data pipeline):

1. read the scene; build its 2D segmentation GT and depth image at native resolution from *all*
   depth points (:mod:`mtc.data.seg_gt`);
2. sample ``num_points`` points (:func:`~mtc.data.transforms.sample_point_indices`);
3. optionally paint them: the C cached class probabilities at each point's native pixel
   (:class:`~mtc.data.painter_cache.PainterCache`);
4. training only: flip / rotate / scale the points and boxes, folded into Rtilt;
5. resize the image (training: random short side; evaluation: ``eval_short_side`` or native),
   folded into K; training only: photometric distortion; then normalisation.

A sample is one scene's share of the batch of :mod:`mtc.data.batch` (torch tensors), which
:func:`mtc.data.collate.collate_scenes` stacks and pads::

    points        (N, 4 + P) float32   xyz, height above the floor, P painted probabilities
    point_pixels  (N, 2) float32       (u, v) in this sample's image
    image_rgb     (H, W, 3) uint8      augmented RGB (collate normalises it into ``image``)
    image_depth   (H, W) float32       depth / max_depth clipped to [0, 1] (``image`` channel 3)
    image_size    (2,) int64           (H, W)
    seg_gt        (H, W) uint8         0 background, 1..10 classes, 255 ignore
    gt_boxes      (M, 7) float32, gt_labels (M,) int64, calib_Rtilt (3, 3), calib_K (3, 3) float32
    scene_id      str

The image travels as uint8 and is normalised straight into the padded batch, which keeps a
sample 4x smaller (2 MB instead of 8 MB at 600x828) for the same collate time (measured in
scripts/bench_data.py).

Randomness. Every random draw comes from a ``numpy.random.Generator`` seeded from a key, one
generator per stream (point sampling, point augmentation, image augmentation), so switching one
augmentation off leaves the others' draws unchanged:

* training: key ``(seed, epoch, scene number)``. :class:`EpochSampler` hands the dataset
  ``SampleKey(index, epoch)`` keys, so each epoch is fresh and any epoch is reproducible however
  many workers load it, persistent or not; Lightning calls its ``set_epoch`` every epoch (without
  it, each pass over the sampler counts as the next epoch). A plain integer index uses
  ``dataset.epoch`` (``set_epoch``);
* evaluation: key ``(sampling_seed, scene number)``, the same points every epoch; the paper's
  "evaluate 5 times with different point-sampling seeds" is ``sampling_seed = 0..4``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from ..checks import whole_number
from ..geometry import depth_to_pixel
from . import batch as keys
from .collate import SAMPLE_IMAGE_DEPTH, SAMPLE_IMAGE_RGB
from .errors import DataError, first_few
from .painter_cache import PainterCache
from .sunrgbd import Scene, SUNRGBDReader, scene_file_name
from .transforms import (
    DEFAULT_MAX_DEPTH,
    AugmentationConfig,
    ImageResize,
    PointTransform,
    floor_height,
    normalize_depth,
    photometric_distortion,
    random_point_transform,
    random_short_side,
    sample_point_indices,
)

# Random streams, one generator each.
STREAM_SAMPLING, STREAM_POINT_AUG, STREAM_IMAGE_AUG = 0, 1, 2
# Scenes (first, last and evenly between) whose painter maps are checked against their files when a
# painted dataset is built: a few milliseconds each.
PAINT_SPOT_CHECKS = 4
_MODE_TRAIN, _MODE_EVAL = 0, 1


class SampleKey(NamedTuple):
    """What :class:`EpochSampler` yields: a dataset index and the epoch it is drawn for."""

    index: int
    epoch: int


def distributed_world() -> tuple[int, int]:
    """(world size, rank) of the initialised default process group; (1, 0) without one."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_world_size(), torch.distributed.get_rank()
    return 1, 0


class EpochSampler(DistributedSampler):
    """Yields ``SampleKey(index, epoch)`` over a dataset, shuffled per epoch from ``(seed, epoch)``.

    ``set_epoch(e)`` (Lightning calls it at the start of every epoch) fixes the next pass's epoch;
    a pass without a preceding ``set_epoch`` counts as the epoch after the last one.

    **DDP.** The sampler shards itself, like ``DistributedSampler`` (whose subclass it is, so that
    Lightning does not wrap it in a second, re-shuffling sampler): every rank draws the same
    permutation of ``(seed, epoch)``, padded with its first indices to a multiple of the world
    size (every rank must run as many steps, or the gradient all-reduce hangs), and takes every
    ``world``-th position from its rank. ``num_replicas`` / ``rank`` default to the initialised
    process group, read at each pass (1 and 0 without one); ``len()`` is the per-rank count.

    **Resume.** ``resume(epoch, consumed)`` makes the next pass epoch ``epoch`` and skips the first
    ``consumed`` keys of this rank's share of it -- those a run killed mid-epoch had trained on --
    so a resumed run sees exactly the samples the uninterrupted run would (data are a pure
    function of seed, epoch and position; :class:`mtc.engine.resume.DataPosition` stores them).
    """

    def __init__(self, num_samples: int, shuffle: bool = True, seed: int = 0, num_replicas: int | None = None,
                 rank: int | None = None):
        # Not DistributedSampler.__init__: it would ask torch.distributed for the world now, and the
        # attributes it sets mean per-rank counts; this class keeps the dataset size.
        self.dataset_size = whole_number(num_samples, "num_samples", 0)
        if (num_replicas is None) != (rank is None):
            raise ValueError("EpochSampler: give both num_replicas and rank, or neither (the process group's)")
        if num_replicas is not None and not 0 <= rank < num_replicas:
            raise ValueError(f"EpochSampler: rank {rank} outside [0, {num_replicas})")
        self.shuffle = shuffle
        self.seed = seed
        self._world = None if num_replicas is None else (int(num_replicas), int(rank))
        self.epoch = 0
        self._epoch_used = False
        self._skip: tuple[int, int] | None = None

    @property
    def world(self) -> tuple[int, int]:
        """(number of ranks, this rank)."""
        return self._world if self._world is not None else distributed_world()

    # DistributedSampler's attributes, for code that reads them.
    num_replicas = property(lambda self: self.world[0])
    rank = property(lambda self: self.world[1])
    num_samples = property(lambda self: len(self))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        self._epoch_used = False

    def resume(self, epoch: int, consumed: int) -> None:
        """Make the next pass epoch ``epoch``, without the first ``consumed`` keys of this rank's share."""
        if consumed < 0:
            raise ValueError(f"EpochSampler.resume: consumed must be >= 0, got {consumed}")
        self.set_epoch(epoch)
        self._skip = (int(epoch), int(consumed)) if consumed else None

    def __len__(self) -> int:
        world, _ = self.world
        return math.ceil(self.dataset_size / world)

    def __iter__(self) -> Iterator[SampleKey]:
        if self._epoch_used:
            self.epoch += 1
        self._epoch_used = True
        epoch = self.epoch
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.dataset_size)
        else:
            order = np.arange(self.dataset_size)
        world, rank = self.world
        if world > 1 and order.size:
            order = np.resize(order, len(self) * world)[rank::world]  # np.resize pads by repeating
        if self._skip is not None:
            skip_epoch, consumed = self._skip
            self._skip = None
            if skip_epoch == epoch:
                order = order[consumed:]
        return (SampleKey(int(index), epoch) for index in order)


class EvaluationSampler(DistributedSampler):
    """Indices ``0..n-1`` in order -- every scene exactly once over all ranks, each in the batch it
    has in a single process.

    Under DDP the shards are whole batches: rank ``r`` of ``w`` takes batches ``r, r + w, ...`` of
    the single-process sequence (``batch_size`` scenes each), with *no* padding. Two reasons: the
    ``DistributedSampler`` Lightning would put here repeats scenes to even out the shards, and a
    repeated scene counts twice in AP and mIoU; and a scene's 2D prediction depends on its batch
    mates, because the images are padded to the largest of the batch and the padding reaches the
    valid pixels through the convolutions and the ASPP image pooling -- the same batches give the
    same predictions as one process. Uneven shards are safe for evaluation (the metrics gather once,
    at the end), but not an empty one: the first validation forward after a training step
    broadcasts DDP's buffers, so every rank needs a batch (mtc-train refuses fewer validation
    batches than ranks before the fit). The world is read from the process group at each pass, so
    once it is destroyed the same loader yields every scene to a single process. A
    ``DistributedSampler`` subclass, so that Lightning leaves it in place.
    """

    def __init__(self, num_samples: int, batch_size: int = 1):
        self.dataset_size = whole_number(num_samples, "num_samples", 0)
        self.batch_size = whole_number(batch_size, "batch_size", 1)

    num_replicas = property(lambda self: distributed_world()[0])
    rank = property(lambda self: distributed_world()[1])
    num_samples = property(lambda self: len(self))

    def _indices(self) -> list[int]:
        world, rank = distributed_world()
        starts = range(rank * self.batch_size, self.dataset_size, world * self.batch_size)
        return [index for start in starts for index in range(start, min(start + self.batch_size, self.dataset_size))]

    def __len__(self) -> int:
        return len(self._indices())

    def __iter__(self) -> Iterator[int]:
        return iter(self._indices())

    def set_epoch(self, epoch: int) -> None:
        """Evaluation order does not depend on the epoch."""


@dataclass
class PreparedSample:
    """A sample and how it was made (for tests, visualisation and debugging)."""

    sample: dict
    scene: Scene
    point_indices: np.ndarray   # (N,) int64 into scene.points
    native_pixels: np.ndarray   # (N, 2) float64 projection of the sampled points in the native image
    point_transform: PointTransform
    resize: ImageResize


def check_sampling_settings(num_points, seed, sampling_seed, max_depth, eval_short_side) -> None:
    """ValueError naming the first bad one; the DataModule checks them too, when it is built (its
    datasets are made in setup, once the fit has begun)."""
    whole_number(num_points, "num_points", 1)
    if seed is not None:
        whole_number(seed, "seed", 0)
    whole_number(sampling_seed, "sampling_seed", 0)
    if not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    if eval_short_side is not None and eval_short_side <= 0:
        raise ValueError(f"eval_short_side must be positive or None, got {eval_short_side}")


class SUNRGBDDataset(Dataset):
    """Scenes of one split as sample dictionaries (see the module docstring).

    Args:
        root: the ``sunrgbd_trainval`` folder.
        split: ``"train"`` or ``"val"`` (whose split file lists the scenes), unless ``scene_ids``.
        label_version: ``"v2"`` or ``"v1"``.
        num_points: points per sample (20,000 in the paper).
        train: augment (with ``augmentation``) and seed by epoch; otherwise no augmentation and
            seed by ``sampling_seed``.
        augmentation: AugmentationConfig, a mapping of its fields, or None for the paper's.
        eval_short_side: evaluation resize of the shorter image side; None keeps native size.
        painter_cache_dir: a painter cache to paint the points from; None for unpainted points.
        painter_channels: channels the painter cache must have (None: whatever it has).
        painter_source: the producer the painter cache must be of (None: whatever it is).
        seed: training seed; sampling_seed: evaluation seed (both >= 0).
        max_depth: metres mapped to 1 in the depth channel (DEFAULT_MAX_DEPTH, 8 m).
        point_cache_dir: the reader's point cache (default ``ROOT/mtc_cache``).
        scene_ids: explicit scene ids instead of the split file.
    """

    def __init__(self, root: str | Path, split: str = "train", *, label_version: str = "v2",
                 num_points: int = 20000, train: bool = False,
                 augmentation: AugmentationConfig | dict | None = None, eval_short_side: int | None = None,
                 painter_cache_dir: str | Path | None = None, painter_channels: int | None = None,
                 painter_source: str | None = None, seed: int = 0, sampling_seed: int = 0,
                 max_depth: float = DEFAULT_MAX_DEPTH,
                 point_cache_dir: str | Path | None = None, scene_ids: list[str] | None = None):
        check_sampling_settings(num_points, seed, sampling_seed, max_depth, eval_short_side)
        self.reader = SUNRGBDReader(root, label_version=label_version, cache_dir=point_cache_dir)
        self.split = split
        self.scene_ids = ([scene_file_name(s) for s in scene_ids] if scene_ids is not None
                          else self.reader.scene_ids(split))
        self.num_points = int(num_points)
        self.train = bool(train)
        self.augmentation = AugmentationConfig.from_value(augmentation)
        self.eval_short_side = eval_short_side
        self._check_scene_files()
        self.painter = (PainterCache(painter_cache_dir, painter_channels, painter_source)
                        if painter_cache_dir is not None else None)
        if self.painter is not None:
            self._check_painted()
        self.seed = int(seed)
        self.sampling_seed = int(sampling_seed)
        self.max_depth = float(max_depth)
        self.epoch = 0

    def _check_scene_files(self) -> None:
        """Every scene's files are there, checked here (four stats a scene: 0.1 ms on a busy 2-core VM,
        about a second for all of SUN RGB-D) rather than when a loader worker first meets the gap,
        maybe hours into training."""
        missing = {scene_id: paths for scene_id in self.scene_ids if (paths := self.reader.missing_files(scene_id))}
        if missing:
            shown = first_few((f"{scene_id}: {', '.join(str(path.relative_to(self.reader.root)) for path in paths)}"
                               for scene_id, paths in missing.items()), separator="; ", noun="scenes")
            raise DataError(f"{len(missing)} of the {len(self.scene_ids)} {self.split} scenes have missing files "
                            f"({shown}); `mtc-data check` lists every bad file", path=self.reader.root)

    def _check_painted(self) -> None:
        """Every scene has its map (a stat each), and a few scenes' maps were predicted from the files
        they have now (a hash of their image and calibration each, the depth's digest from the point
        cache where it is current): checked here rather than when a loader worker first meets the
        problem, maybe an epoch into training. The few catch a cache of another version of the
        dataset; one scene edited since is found when it is read."""
        unpainted = [scene_id for scene_id in self.scene_ids if not self.painter.path(scene_id).is_file()]
        if unpainted:
            raise DataError(f"the painter cache has no map for {len(unpainted)} of the {len(self.scene_ids)} "
                            f"{self.split} scenes ({first_few(unpainted)}): paint them "
                            "(`mtc-paint <Painter checkpoint> paint.out=<this cache>`) or name the cache painted "
                            "for this dataset", path=self.painter.root)
        checks = min(PAINT_SPOT_CHECKS, len(self.scene_ids))
        for scene_id in dict.fromkeys(self.scene_ids[round(i * (len(self.scene_ids) - 1) / max(checks - 1, 1))]
                                      for i in range(checks)):
            changed = self.painter.changed_input(scene_id, self.reader.painter_inputs(scene_id))
            if changed is not None:
                subject, _, _ = changed
                raise DataError(f"the painter cache's map of this {self.split} scene was predicted from another "
                                f"{subject}: the cache belongs to another version of the dataset; repaint it "
                                "(`mtc-paint <Painter checkpoint> paint.out=<this cache>`) or name the cache painted "
                                "for these files", scene_id, self.painter.path(scene_id))

    def __len__(self) -> int:
        return len(self.scene_ids)

    def set_epoch(self, epoch: int) -> None:
        """Epoch for plain integer indices (training); SampleKeys carry their own."""
        self.epoch = int(epoch)

    @property
    def num_painted_channels(self) -> int:
        return self.painter.num_channels if self.painter is not None else 0

    def generator(self, scene_id: str, epoch: int, stream: int) -> np.random.Generator:
        """The generator of one random stream of one scene (see the module docstring)."""
        number = int(scene_id)
        if self.train:
            return np.random.default_rng([_MODE_TRAIN, self.seed, epoch, number, stream])
        return np.random.default_rng([_MODE_EVAL, self.sampling_seed, 0, number, stream])

    def __getitem__(self, key: int | SampleKey | tuple[int, int]) -> dict:
        if isinstance(key, tuple):
            index, epoch = key
        else:
            index, epoch = key, self.epoch
        return self.prepare(int(index), int(epoch)).sample

    def prepare(self, index: int, epoch: int = 0, timings: dict[str, float] | None = None) -> PreparedSample:
        """The sample of scene ``index`` for ``epoch`` (ignored in evaluation), with its provenance.

        ``timings``, when given, accumulates the seconds each stage took (scripts/bench_data.py).
        """
        if not 0 <= index < len(self.scene_ids):
            raise IndexError(f"index {index} out of range for {len(self.scene_ids)} scenes")
        watch = _Stopwatch(timings)
        scene_id = self.scene_ids[index]
        with watch("read scene + 2D maps"):
            scene = self.reader.read_scene(scene_id, with_maps=True)
        height, width = scene.height, scene.width
        seg_gt, depth_image = scene.seg_gt, scene.depth_image

        with watch("sampling"):
            indices = sample_point_indices(len(scene.points), self.num_points,
                                           self.generator(scene_id, epoch, STREAM_SAMPLING))
            # np.take of whole rows gathers 1.5x faster than fancy indexing with a column slice.
            xyz = np.take(scene.points, indices, axis=0)[:, :3].astype(np.float64)
            native_pixels, _ = depth_to_pixel(xyz, scene.calib.Rtilt, scene.calib.K)
        with watch("painting"):
            painted = (self.painter.sample(scene_id, native_pixels, (height, width), scene.painter_inputs)
                       if self.painter is not None
                       else np.zeros((len(xyz), 0), dtype=np.float32))

        augment = self.augmentation if self.train else AugmentationConfig.none()
        with watch("point aug"):
            transform = random_point_transform(self.generator(scene_id, epoch, STREAM_POINT_AUG), augment)
            xyz = transform.apply_points(xyz)
            boxes = transform.apply_boxes(scene.boxes)
            Rtilt = transform.apply_rtilt(scene.calib.Rtilt)
            height_above_floor = xyz[:, 2] - floor_height(xyz[:, 2])
            points = np.concatenate([xyz, height_above_floor[:, None], painted], axis=1).astype(np.float32)

        with watch("image aug"):
            image_rng = self.generator(scene_id, epoch, STREAM_IMAGE_AUG)
            drawn_short_side = random_short_side(image_rng, augment.short_side_range)  # always drawn: see above
            if self.train:
                short_side = drawn_short_side if augment.resize else None
            else:
                short_side = self.eval_short_side
            resize = ImageResize.to_short_side((height, width), short_side)
            rgb = resize.apply_image(scene.image)
            if augment.photometric:
                rgb = photometric_distortion(rgb, image_rng, augment.photometric_config)
            depth_channel = normalize_depth(resize.apply_nearest(depth_image), self.max_depth)
            seg_gt = np.ascontiguousarray(resize.apply_nearest(seg_gt))

        sample = {
            keys.POINTS: torch.from_numpy(points),
            keys.POINT_PIXELS: torch.from_numpy(resize.map_pixels(native_pixels).astype(np.float32)),
            SAMPLE_IMAGE_RGB: torch.from_numpy(np.ascontiguousarray(rgb)),
            SAMPLE_IMAGE_DEPTH: torch.from_numpy(depth_channel),
            keys.IMAGE_SIZE: torch.tensor(resize.target_hw, dtype=torch.int64),
            keys.SEG_GT: torch.from_numpy(seg_gt),
            keys.GT_BOXES: torch.from_numpy(boxes.astype(np.float32)),
            keys.GT_LABELS: torch.from_numpy(scene.labels.astype(np.int64)),
            keys.CALIB_RTILT: torch.from_numpy(Rtilt.astype(np.float32)),
            keys.CALIB_K: torch.from_numpy(resize.apply_intrinsics(scene.calib.K).astype(np.float32)),
            keys.SCENE_ID: scene_id,
        }
        return PreparedSample(sample=sample, scene=scene, point_indices=indices, native_pixels=native_pixels,
                              point_transform=transform, resize=resize)


class _Stopwatch:
    """``with watch("stage"):`` adds the stage's seconds to a dict; does nothing without one."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings = timings
        self.stage = ""
        self.start = 0.0

    def __call__(self, stage: str) -> "_Stopwatch":
        self.stage = stage
        return self

    def __enter__(self) -> None:
        if self.timings is not None:
            self.start = time.perf_counter()

    def __exit__(self, *exc) -> None:
        if self.timings is not None:
            self.timings[self.stage] = self.timings.get(self.stage, 0.0) + time.perf_counter() - self.start

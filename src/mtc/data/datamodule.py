"""``SUNRGBDDataModule``: SUN RGB-D train / val / test loaders for Lightning (Hydra instantiates it).

SUN RGB-D has no labelled test split, so ``test`` is the ``val`` split, evaluated like ``val``
(no augmentation, point sampling seeded by ``sampling_seed``). An evaluation can also read the
``train`` split that way (:meth:`SUNRGBDDataModule.evaluation_dataloader`: the training scenes as the
model sees them at test time, e.g. for the train side of Table 2's 2D gap). Training uses an
:class:`~mtc.data.dataset.EpochSampler`, so each epoch draws fresh, reproducible randomness
whatever the number of workers.

DDP: both samplers shard themselves (Lightning leaves them in place): training pads the shards
to equal length, evaluation (:class:`~mtc.data.dataset.EvaluationSampler`) shards whole batches and does not, so the
gathered metrics count every validation scene exactly once. Resume: the training sampler starts
at the trainer's restored epoch, and :meth:`SUNRGBDDataModule.resume_training` (called by
:class:`mtc.engine.resume.DataPosition`) skips the batches a run killed mid-epoch had already
trained on. The loaders draw their worker base seeds from their own generator, not torch's global
one, so creating a loader does not shift the random stream the model's dropout draws from.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from pathlib import Path

import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader

from ..checks import whole_number
from .collate import DEFAULT_PAD_MULTIPLE, SceneCollator
from .dataset import EpochSampler, EvaluationSampler, SUNRGBDDataset, check_sampling_settings
from .errors import DataError
from .folds import HeldOutFold
from .sunrgbd import SUNRGBDReader, check_label_version
from .transforms import DEFAULT_MAX_DEPTH, AugmentationConfig

_SEED_MODULUS = 2**31
EVALUATION_SPLITS = ("val", "test", "train")
_TRAIN_EVALUATION = "train_evaluation"   # the datasets key of the unaugmented train split


def evaluation_batch_size(batch_size: int, eval_batch_size: int | None) -> int:
    """The validation and test batches' size: ``eval_batch_size``, the training's where it is unset."""
    return int(eval_batch_size or batch_size)


def drops_a_single_scene(num_samples: int, batch_size: int) -> bool:
    """Whether an epoch of ``num_samples`` (this rank's) in batches of ``batch_size`` would end with a
    batch of one scene, which the training loader drops (``drop_last`` of :class:`SUNRGBDDataModule`)."""
    return batch_size > 1 and num_samples % batch_size == 1


class SUNRGBDDataModule(pl.LightningDataModule):
    """SUN RGB-D loaders yielding batches of :mod:`mtc.data.batch`.

    Args:
        root: the ``sunrgbd_trainval`` folder.
        label_version: ``"v2"`` (standard) or ``"v1"``.
        num_points: points sampled per scene (20,000 in the paper).
        batch_size: training batch size; ``eval_batch_size`` for val / test (default: the same).
        num_workers: DataLoader worker processes.
        augmentation: :class:`~mtc.data.transforms.AugmentationConfig` or a mapping of its fields
            (None: the paper's: flip, +-30 deg, x[0.85, 1.15], short side [480, 600], photometric).
        eval_short_side: shorter image side for val / test (None: native resolution, no resize).
        painter_cache_dir: painter cache to paint the points from (None: unpainted points).
        painter_channels: channels the painter cache must have (None: accept its meta.json).
        painter_source: the producer the painter cache must be of (meta.json's ``source``; mtc-train
            records the one its run trained on, so that a cache painted again since is refused).
        point_cache_dir: the point cache ``mtc-data cache`` wrote (default ``ROOT/mtc_cache``).
        seed: training randomness; None takes ``torch.initial_seed()`` at setup, so
            ``pl.seed_everything`` controls it.
        sampling_seed: val / test point-sampling seed (the paper evaluates seeds 0..4).
        max_depth: metres mapped to 1 in the depth channel (8 m: SUN RGB-D's depth clip).
        pad_multiple: padded image sides are multiples of this (the 2D network's stride).
        pin_memory: pin batches (only when CUDA is available).
        persistent_workers: keep workers between epochs (only when num_workers > 0).
        drop_last: drop the last, smaller training batch. Without it, a last batch of a single scene
            is dropped all the same (when ``batch_size`` > 1): BatchNorm cannot train on one image of
            a 1x1 map (DeepLabV3+'s image pooling raises), and SUN RGB-D's 5,285 training scenes
            leave one over at batch sizes 2 and 4. The shuffle drops a different scene each epoch.
        held_out_fold: ``{index: k, folds: K}`` (:class:`~mtc.data.folds.HeldOutFold`): the train split
            without its fold k of K, for training as for evaluating it (the Painters of cross-fitted
            painting, :mod:`mtc.engine.pointpainting`); None: the whole split.
    """

    def __init__(self, root: str | Path, label_version: str = "v2", num_points: int = 20000, batch_size: int = 8,
                 num_workers: int = 4, augmentation: AugmentationConfig | dict | None = None,
                 eval_short_side: int | None = None, painter_cache_dir: str | Path | None = None,
                 painter_channels: int | None = None, painter_source: str | None = None,
                 point_cache_dir: str | Path | None = None,
                 seed: int | None = None, sampling_seed: int = 0, max_depth: float = DEFAULT_MAX_DEPTH,
                 pad_multiple: int = DEFAULT_PAD_MULTIPLE, pin_memory: bool = True,
                 persistent_workers: bool = False, drop_last: bool = False, eval_batch_size: int | None = None,
                 held_out_fold: HeldOutFold | Mapping | None = None):
        super().__init__()
        whole_number(batch_size, "batch_size", 1)
        if eval_batch_size is not None:
            whole_number(eval_batch_size, "eval_batch_size", 1)
        whole_number(num_workers, "num_workers", 0)
        check_sampling_settings(num_points, seed, sampling_seed, max_depth, eval_short_side)
        self.root = Path(root)
        self.label_version = check_label_version(label_version)  # the same: the reader is made in setup
        self.num_points = num_points
        self.batch_size = batch_size
        self.eval_batch_size = evaluation_batch_size(batch_size, eval_batch_size)
        self.num_workers = num_workers
        self.augmentation = AugmentationConfig.from_value(augmentation)
        self.eval_short_side = eval_short_side
        self.painter_cache_dir = painter_cache_dir
        self.painter_channels = painter_channels
        self.painter_source = painter_source
        self.point_cache_dir = point_cache_dir
        self.seed = seed
        self.sampling_seed = sampling_seed
        self.max_depth = max_depth
        self.collate = SceneCollator(pad_multiple)
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers
        self.drop_last = drop_last
        self.held_out_fold = HeldOutFold.from_value(held_out_fold)
        self.datasets: dict[str, SUNRGBDDataset] = {}
        self._resume_at: tuple[int, int] | None = None  # (epoch, batches already trained in it)

    def _check_files(self) -> None:
        if not self.root.is_dir():
            raise DataError("SUN RGB-D root folder does not exist (set data.root)", path=self.root)
        reader = SUNRGBDReader(self.root, self.label_version)
        for split in ("train", "val"):
            if not reader.split_path(split).is_file():
                raise DataError(f"the {split} split file is missing", path=reader.split_path(split))
        reader.check_splits_disjoint()

    def _scene_ids(self, split: str) -> list[str] | None:
        """The scenes of ``split`` when not its whole split file (a held-out fold of train)."""
        if split != "train" or self.held_out_fold is None:
            return None
        reader = SUNRGBDReader(self.root, self.label_version)
        scene_ids = reader.scene_ids("train")
        if len(scene_ids) < self.held_out_fold.folds:
            raise DataError(f"the train split has {len(scene_ids)} scenes, too few for "
                            f"{self.held_out_fold.folds} folds (data.held_out_fold)", path=reader.split_path("train"))
        return self.held_out_fold.training(scene_ids)

    def _dataset(self, split: str, train: bool, painted: bool = True) -> SUNRGBDDataset:
        seed = self.seed if self.seed is not None else torch.initial_seed() % _SEED_MODULUS
        return SUNRGBDDataset(
            self.root, split, label_version=self.label_version, num_points=self.num_points, train=train,
            augmentation=self.augmentation, eval_short_side=self.eval_short_side,
            painter_cache_dir=self.painter_cache_dir if painted else None,
            painter_channels=self.painter_channels if painted else None,
            painter_source=self.painter_source if painted else None, seed=seed,
            sampling_seed=self.sampling_seed, max_depth=self.max_depth, point_cache_dir=self.point_cache_dir,
            scene_ids=self._scene_ids(split))

    def evaluation_dataset(self, split: str, painted: bool = False) -> SUNRGBDDataset:
        """The unaugmented dataset of any split (train included), e.g. to paint it; ``painted=False``
        reads no painter cache (the configured one may be the cache being written)."""
        self._check_files()
        return self._dataset(split, train=False, painted=painted)

    def setup(self, stage: str | None = None) -> None:
        """Check the files and build the datasets of ``stage`` (fit / validate / test / predict / None)."""
        self._check_files()
        if stage in ("fit", None) and "train" not in self.datasets:
            self.datasets["train"] = self._dataset("train", train=True)
        if stage in ("fit", "validate", "test", "predict", None) and "val" not in self.datasets:
            self.datasets["val"] = self._dataset("val", train=False)

    def set_sampling_seed(self, seed: int) -> None:
        """Point-sampling seed of val / test (the paper evaluates seeds 0..4); it holds for every
        val / test dataloader made afterwards (each makes its own workers)."""
        self.sampling_seed = whole_number(seed, "sampling_seed", 0)
        for name in ("val", _TRAIN_EVALUATION):
            if name in self.datasets:
                self.datasets[name].sampling_seed = self.sampling_seed

    def _require(self, split: str) -> SUNRGBDDataset:
        if split not in self.datasets:
            raise RuntimeError(f"call setup() before asking for the {split} dataloader")
        return self.datasets[split]

    def _loader(self, dataset: SUNRGBDDataset, batch_size: int, **kwargs) -> DataLoader:
        workers = self.num_workers
        # No worker_init_fn: every random draw is seeded per sample, and OpenCV must not be
        # reconfigured in a forked worker (cv2.setNumThreads there deadlocked once the parent had
        # used OpenCV's thread pool: observed with 2 workers).
        # Its own generator: a DataLoader iterator otherwise draws its base seed from torch's global
        # RNG, and a resumed run creates its iterators at other points of that stream.
        generator = torch.Generator().manual_seed(int(dataset.seed))
        return DataLoader(dataset, batch_size=batch_size, num_workers=workers, collate_fn=self.collate,
                          pin_memory=self.pin_memory and torch.cuda.is_available(),
                          persistent_workers=self.persistent_workers and workers > 0, generator=generator,
                          **kwargs)

    def resume_training(self, epoch: int, batches_done: int) -> None:
        """The next training loader starts in ``epoch`` after its first ``batches_done`` batches (of
        this rank), if the trainer resumes in that epoch; a resumed run calls it before asking for
        the loader (:class:`mtc.engine.resume.DataPosition`)."""
        self._resume_at = (whole_number(epoch, "resume_training: epoch", 0),
                           whole_number(batches_done, "resume_training: batches_done", 0))

    def training_order(self) -> dict[str, int]:
        """What fixes which scenes each training batch of an epoch holds, besides the epoch and the
        number of processes: the training scenes (a CRC-32 of their ids, and their count), the
        sampler's seed and the batch size of a rank. A mid-epoch resume skips its first
        ``batches_done * batch_size`` keys of the epoch's order, so it may change none of these
        (:class:`mtc.engine.resume.DataPosition` compares them); plain ints, for the checkpoint."""
        dataset = self._require("train")
        ids = zlib.crc32("\n".join(dataset.scene_ids).encode())
        return {"scenes": len(dataset), "scene_ids_crc32": ids, "seed": int(dataset.seed),
                "batch_size": int(self.batch_size)}

    def _trainer_epoch(self) -> int:
        trainer = getattr(self, "trainer", None)
        return int(trainer.current_epoch) if trainer is not None else 0

    def train_dataloader(self) -> DataLoader:
        dataset = self._require("train")
        sampler = EpochSampler(len(dataset), shuffle=True, seed=dataset.seed)
        # Lightning creates the iterator (and fetches a batch) before it calls set_epoch: a resumed
        # run must start at its restored epoch, not at 0.
        epoch = self._trainer_epoch()
        sampler.set_epoch(epoch)
        loader = self._loader(dataset, self.batch_size, sampler=sampler,
                              drop_last=self.drop_last or drops_a_single_scene(len(sampler), self.batch_size))
        if self._resume_at is not None:
            resume_epoch, batches_done = self._resume_at
            self._resume_at = None
            if resume_epoch == epoch and 0 < batches_done < len(loader):
                sampler.resume(epoch, batches_done * self.batch_size)
        return loader

    def val_dataloader(self) -> DataLoader:
        dataset = self._require("val")
        return self._loader(dataset, self.eval_batch_size, sampler=EvaluationSampler(len(dataset), self.eval_batch_size))

    def test_dataloader(self) -> DataLoader:
        """The val split (SUN RGB-D has no labelled test split), evaluated like val."""
        return self.val_dataloader()

    def evaluation_dataloader(self, split: str = "val") -> DataLoader:
        """The loader of an evaluation pass over ``split`` (:data:`EVALUATION_SPLITS`): ``val`` and
        ``test`` are :meth:`val_dataloader`; ``train`` is the training scenes loaded as val is --
        unaugmented, at ``eval_short_side``, painted from the same cache, point-sampled with
        ``sampling_seed``.

        Raises:
            ValueError: an unknown split (a typo would otherwise evaluate another split silently).
        """
        if split not in EVALUATION_SPLITS:
            raise ValueError(f"unknown evaluation split {split!r}: one of {', '.join(EVALUATION_SPLITS)}")
        if split != "train":
            return self.val_dataloader()
        if _TRAIN_EVALUATION not in self.datasets:
            self._check_files()
            self.datasets[_TRAIN_EVALUATION] = self._dataset("train", train=False)
        dataset = self.datasets[_TRAIN_EVALUATION]   # its sampling seed: set at creation and by set_sampling_seed
        return self._loader(dataset, self.eval_batch_size, sampler=EvaluationSampler(len(dataset), self.eval_batch_size))

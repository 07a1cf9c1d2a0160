"""SUNRGBDDataset, collate and SUNRGBDDataModule on the four real scenes: every sampled point keeps
its exact pixel through augmentation, randomness is seeded as documented, batches follow the
batch contract, and it all works from DataLoader workers and under a Lightning Trainer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from mtc.data import batch as keys
from mtc.data.classes import SEG_IGNORE
from mtc.data.collate import SAMPLE_IMAGE_DEPTH, SAMPLE_IMAGE_RGB, collate_scenes
from mtc.data.datamodule import SUNRGBDDataModule, drops_a_single_scene
from mtc.data.dataset import EpochSampler, SampleKey, SUNRGBDDataset
from mtc.data.errors import DataError
from mtc.data.painter_cache import PainterCacheWriter
from mtc.data.seg_gt import point_seg_labels
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.data.transforms import AugmentationConfig, normalize_image
from mtc.geometry import depth_to_pixel, points_in_boxes

ALL_SCENES = ["000001", "000002", "000003", "000004"]
NO_PHOTOMETRIC = AugmentationConfig(photometric=False, short_side_range=(400, 700))


@pytest.fixture(scope="module")
def point_cache(sunrgbd_mini: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The point clouds as .npy (np.load instead of loadmat keeps the tests fast)."""
    root = tmp_path_factory.mktemp("point_cache")
    reader = SUNRGBDReader(sunrgbd_mini, cache_dir=root)
    for scene_id in ALL_SCENES:
        reader.cache_points(scene_id)
    return root


@pytest.fixture(scope="module")
def make_dataset(sunrgbd_mini: Path, point_cache: Path):
    def make(**kwargs) -> SUNRGBDDataset:
        kwargs.setdefault("scene_ids", ALL_SCENES)
        kwargs.setdefault("num_points", 5000)
        return SUNRGBDDataset(sunrgbd_mini, point_cache_dir=point_cache, **kwargs)
    return make


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    height, width = image.shape[:2]
    x, y = np.clip(uv[:, 0], 0, width - 1), np.clip(uv[:, 1], 0, height - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), width - 2), np.minimum(np.floor(y).astype(int), height - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = image.astype(np.float64)
    return (im[y0, x0] * (1 - fx) * (1 - fy) + im[y0, x0 + 1] * fx * (1 - fy)
            + im[y0 + 1, x0] * (1 - fx) * fy + im[y0 + 1, x0 + 1] * fx * fy)


def local_range(image: np.ndarray, pixels: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of each RGB channel over the (2r+1)^2 native pixels around each pixel."""
    height, width = image.shape[:2]
    low = np.full((len(pixels), 3), 255.0)
    high = np.zeros((len(pixels), 3))
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            values = image[np.clip(pixels[:, 1] + dv, 0, height - 1), np.clip(pixels[:, 0] + du, 0, width - 1)]
            low, high = np.minimum(low, values), np.maximum(high, values)
    return low, high


# -- the sample ---------------------------------------------------------------------------------
def test_a_training_sample_has_the_documented_keys_shapes_and_dtypes(make_dataset):
    sample = make_dataset(train=True)[0]
    height, width = sample[keys.IMAGE_SIZE].tolist()
    assert 480 <= min(height, width) <= 600
    expected = {
        keys.POINTS: ((5000, 4), torch.float32), keys.POINT_PIXELS: ((5000, 2), torch.float32),
        SAMPLE_IMAGE_RGB: ((height, width, 3), torch.uint8), SAMPLE_IMAGE_DEPTH: ((height, width), torch.float32),
        keys.IMAGE_SIZE: ((2,), torch.int64), keys.SEG_GT: ((height, width), torch.uint8),
        keys.GT_BOXES: ((3, 7), torch.float32), keys.GT_LABELS: ((3,), torch.int64),
        keys.CALIB_RTILT: ((3, 3), torch.float32), keys.CALIB_K: ((3, 3), torch.float32),
    }
    for key, (shape, dtype) in expected.items():
        assert tuple(sample[key].shape) == shape and sample[key].dtype == dtype, key
    assert sample[keys.SCENE_ID] == "000001"
    depth = sample[SAMPLE_IMAGE_DEPTH]
    assert depth.min() >= 0 and depth.max() <= 1 and (depth > 0).float().mean() > 0.5


@settings(max_examples=10, deadline=None)
@given(index=st.integers(0, 3), epoch=st.integers(0, 10**6))
def test_every_sampled_point_keeps_its_pixel_through_augmentation(make_dataset, index, epoch):
    """On the real scenes: (a) exact projection, (c) inside the image, (d) the resized image's RGB
    at the point's pixel is the point's own colour within resize tolerance."""
    prepared = make_dataset(train=True, augmentation=NO_PHOTOMETRIC).prepare(index, epoch)
    sample, scene = prepared.sample, prepared.scene
    points = sample[keys.POINTS].double().numpy()
    pixels = sample[keys.POINT_PIXELS].double().numpy()
    uv, _ = depth_to_pixel(points[:, :3], sample[keys.CALIB_RTILT].double().numpy(),
                           sample[keys.CALIB_K].double().numpy())
    np.testing.assert_allclose(uv, pixels, atol=1e-3)  # (a)
    height, width = sample[keys.IMAGE_SIZE].tolist()
    rounded = np.rint(pixels).astype(int)
    assert (rounded >= 0).all() and (rounded[:, 0] < width).all() and (rounded[:, 1] < height).all()  # (c)
    # (d): bilinear samples of the resized image stay within the colours of the native pixels it
    # blends (a window wider than 1 / scale), and are far closer than one native pixel off.
    colour = scene.points[prepared.point_indices, 3:6].astype(np.float64) * 255
    native = scene.pixels[prepared.point_indices]
    rgb = sample[SAMPLE_IMAGE_RGB].numpy()
    got = bilinear(rgb, pixels)
    radius = int(np.ceil(1 / prepared.resize.scale_uv.min()))
    low, high = local_range(scene.image, native, radius)
    assert ((got >= low - 1) & (got <= high + 1)).all()
    error = np.abs(got - colour).mean()
    shifted = np.abs(bilinear(rgb, pixels + prepared.resize.scale_uv) - colour).mean()
    assert error < 0.5 * shifted and error < 3.5


def test_evaluation_at_native_size_is_pixel_exact(make_dataset):
    dataset = make_dataset(train=False, scene_ids=["000002"], num_points=20000)
    prepared = dataset.prepare(0)
    sample, scene = prepared.sample, prepared.scene
    assert sample[keys.IMAGE_SIZE].tolist() == [scene.height, scene.width]
    pixels = np.rint(sample[keys.POINT_PIXELS].numpy()).astype(int)
    np.testing.assert_array_equal(pixels, scene.pixels[prepared.point_indices])
    colour = scene.points[prepared.point_indices, 3:6] * 255
    np.testing.assert_allclose(sample[SAMPLE_IMAGE_RGB].numpy()[pixels[:, 1], pixels[:, 0]], colour, atol=1e-3)
    np.testing.assert_allclose(sample[keys.POINTS][:, :3].numpy(), scene.points[prepared.point_indices, :3])
    # One point per pixel in real SUN RGB-D: the GT mask at a point's pixel is that point's label.
    labels = point_seg_labels(scene.points[prepared.point_indices], scene.boxes, scene.labels)
    np.testing.assert_array_equal(sample[keys.SEG_GT].numpy()[pixels[:, 1], pixels[:, 0]], labels)
    assert {0, 1, 8} <= set(np.unique(labels).tolist())  # background, bed, night stand
    np.testing.assert_allclose(sample[SAMPLE_IMAGE_DEPTH].numpy()[pixels[:, 1], pixels[:, 0]],
                               np.clip(scene.depth[prepared.point_indices] / 8.0, 0, 1), atol=1e-6)
    resized = make_dataset(train=False, scene_ids=["000002"], eval_short_side=480)[0]
    assert resized[keys.IMAGE_SIZE].tolist() == [480, 661]


def test_boxes_and_height_follow_the_augmented_points(make_dataset):
    dataset = make_dataset(train=True, num_points=20000)
    for epoch in range(3):
        prepared = dataset.prepare(0, epoch)
        sample, scene = prepared.sample, prepared.scene
        original = scene.points[prepared.point_indices, :3]
        points = sample[keys.POINTS].numpy()
        boxes = sample[keys.GT_BOXES].numpy()
        clear = (points_in_boxes(original, scene.boxes, eps=0.01)
                 == points_in_boxes(original, scene.boxes, eps=-0.01)).all(1)
        np.testing.assert_array_equal(points_in_boxes(points[:, :3], boxes)[clear],
                                      points_in_boxes(original, scene.boxes)[clear])
        assert points_in_boxes(points[:, :3], boxes).sum() > 1000
        np.testing.assert_allclose(points[:, 3], points[:, 2] - np.percentile(points[:, 2], 1.0), atol=1e-5)
        A = prepared.point_transform.matrix
        np.testing.assert_allclose(points[:, :3], original @ A.T, atol=1e-5)
        np.testing.assert_allclose(sample[keys.GT_LABELS].numpy(), scene.labels)


# -- randomness ---------------------------------------------------------------------------------
def test_training_randomness_is_a_function_of_seed_epoch_and_scene(make_dataset):
    dataset = make_dataset(train=True, seed=3)
    first, again = dataset.prepare(1, 7), dataset.prepare(1, 7)
    np.testing.assert_array_equal(first.point_indices, again.point_indices)
    assert first.point_transform == again.point_transform and first.resize == again.resize
    for key in (keys.POINTS, SAMPLE_IMAGE_RGB, keys.CALIB_RTILT, keys.CALIB_K):
        assert torch.equal(first.sample[key], again.sample[key]), key
    other_epoch = dataset.prepare(1, 8)
    assert not np.array_equal(first.point_indices, other_epoch.point_indices)
    assert first.point_transform != other_epoch.point_transform
    other_seed = make_dataset(train=True, seed=4).prepare(1, 7)
    assert not np.array_equal(first.point_indices, other_seed.point_indices)
    # The keys a sampler hands over and plain indices (with set_epoch) give the same sample.
    dataset.set_epoch(7)
    assert torch.equal(dataset[1][keys.POINTS], first.sample[keys.POINTS])
    assert torch.equal(dataset[SampleKey(1, 7)][keys.POINTS], first.sample[keys.POINTS])
    # Switching one augmentation off leaves the other random streams alone.
    no_flip = make_dataset(train=True, seed=3, augmentation=AugmentationConfig(flip_x=False)).prepare(1, 7)
    np.testing.assert_array_equal(no_flip.point_indices, first.point_indices)
    assert no_flip.resize == first.resize and no_flip.point_transform.rotation == first.point_transform.rotation


def test_evaluation_sampling_is_fixed_by_the_sampling_seed(make_dataset):
    dataset = make_dataset(train=False, sampling_seed=0)
    np.testing.assert_array_equal(dataset.prepare(2, 0).point_indices, dataset.prepare(2, 5).point_indices)
    other = make_dataset(train=False, sampling_seed=1).prepare(2)
    assert not np.array_equal(dataset.prepare(2).point_indices, other.point_indices)
    assert dataset.prepare(2).point_transform.matrix.tolist() == np.eye(3).tolist()


def test_a_scene_smaller_than_num_points_is_sampled_with_replacement(make_dataset):
    prepared = make_dataset(train=False, scene_ids=["000003"], num_points=300000).prepare(0)
    assert len(prepared.point_indices) == 300000
    assert len(np.unique(prepared.point_indices)) == len(prepared.scene.points)


def test_epoch_sampler_shuffles_per_epoch_and_counts_passes():
    sampler = EpochSampler(10, seed=1)
    first = list(sampler)
    assert sorted(k.index for k in first) == list(range(10)) and {k.epoch for k in first} == {0}
    second = list(sampler)  # no set_epoch: the next pass is the next epoch
    assert {k.epoch for k in second} == {1} and [k.index for k in second] != [k.index for k in first]
    sampler.set_epoch(0)
    assert list(sampler) == first
    assert [k.index for k in EpochSampler(4, shuffle=False)] == [0, 1, 2, 3]


# -- painted points -----------------------------------------------------------------------------
def test_points_are_painted_from_the_cache_at_their_native_pixels(make_dataset, sunrgbd_mini, tmp_path):
    reader = SUNRGBDReader(sunrgbd_mini)
    writer = PainterCacheWriter(tmp_path, 2, ["background", "object"], downsample=4)
    for scene_id in ALL_SCENES:
        height, width = reader.read_image(scene_id).shape[:2]
        u = np.arange(width, dtype=np.float64)[None].repeat(height, 0)
        first = 0.2 + 0.6 * u / (width - 1)  # affine in u: sampling reproduces it exactly
        writer.write(scene_id, np.stack([first, 1 - first]).astype(np.float32))
    prepared = make_dataset(train=True, painter_cache_dir=tmp_path, painter_channels=2).prepare(3, 1)
    points = prepared.sample[keys.POINTS].numpy()
    assert points.shape == (5000, 6)
    u = prepared.native_pixels[:, 0]
    width = prepared.scene.width
    interior = (u > 4) & (u < width - 5)
    np.testing.assert_allclose(points[interior, 4], (0.2 + 0.6 * u / (width - 1))[interior], atol=0.5 / 255 + 1e-5)
    np.testing.assert_allclose(points[:, 4] + points[:, 5], 1.0, atol=2 / 255)
    with pytest.raises(DataError, match="expects 11"):
        make_dataset(painter_cache_dir=tmp_path, painter_channels=11)


def test_bad_arguments_and_missing_scenes_are_reported(make_dataset):
    with pytest.raises(ValueError, match="num_points"):
        make_dataset(num_points=0)
    with pytest.raises(ValueError, match="max_depth"):
        make_dataset(max_depth=0)
    with pytest.raises(IndexError):
        make_dataset().prepare(4)
    with pytest.raises(DataError, match=r"1 of the 1 train scenes have missing files \(000099: image/000099.jpg, "
                                        r"depth/000099.mat, calib/000099.txt, label/000099.txt\)"):
        make_dataset(scene_ids=["99"])


def test_missing_scene_files_are_found_when_the_dataset_is_made(writable_mini):
    """Not when a loader worker first meets the scene, maybe hours into an epoch. A depth .mat whose
    cloud is cached is not missing: the reader loads the cache."""
    from mtc.data.sunrgbd import SUNRGBDReader

    SUNRGBDReader(writable_mini).cache_points("000002")
    (writable_mini / "depth" / "000002.mat").unlink()
    assert len(SUNRGBDDataset(writable_mini, "train")) == 2
    (writable_mini / "depth" / "000001.mat").unlink()
    (writable_mini / "label" / "000002.txt").unlink()
    with pytest.raises(DataError, match=r"sunrgbd_trainval: 2 of the 2 train scenes have missing files "
                                        r"\(000001: depth/000001.mat; 000002: label/000002.txt\)"):
        SUNRGBDDataset(writable_mini, "train")


# -- collate ------------------------------------------------------------------------------------
def test_collate_pads_to_the_batch_contract(make_dataset):
    dataset = make_dataset(train=True)
    samples = [dataset[SampleKey(i, 0)] for i in range(4)]
    batch = collate_scenes(samples, pad_multiple=32)
    assert list(batch) == list(keys.DATA_KEYS)
    sizes = batch[keys.IMAGE_SIZE]
    height, width = batch[keys.IMAGE].shape[2:]
    assert height % 32 == 0 and width % 32 == 0
    assert height - 32 < sizes[:, 0].max() <= height and width - 32 < sizes[:, 1].max() <= width
    dtypes = {keys.POINTS: torch.float32, keys.POINT_PIXELS: torch.float32, keys.IMAGE: torch.float32,
              keys.IMAGE_VALID: torch.bool, keys.IMAGE_SIZE: torch.int64, keys.SEG_GT: torch.int64,
              keys.GT_BOXES: torch.float32, keys.GT_LABELS: torch.int64, keys.GT_VALID: torch.bool,
              keys.CALIB_RTILT: torch.float32, keys.CALIB_K: torch.float32}
    for key, dtype in dtypes.items():
        assert batch[key].dtype == dtype and batch[key].shape[0] == 4, key
    assert batch[keys.SCENE_ID] == ALL_SCENES
    assert batch[keys.GT_BOXES].shape == (4, 3, 7)
    for i, sample in enumerate(samples):
        h, w = sizes[i].tolist()
        assert batch[keys.IMAGE_VALID][i, :h, :w].all() and batch[keys.IMAGE_VALID][i].sum() == h * w
        expected = normalize_image(sample[SAMPLE_IMAGE_RGB].numpy(), np.zeros((h, w), np.float32))
        np.testing.assert_allclose(batch[keys.IMAGE][i, :3, :h, :w].numpy(), expected[:3], atol=1e-5)
        assert torch.equal(batch[keys.IMAGE][i, 3, :h, :w], sample[SAMPLE_IMAGE_DEPTH])
        assert (batch[keys.IMAGE][i][:, h:] == 0).all() and (batch[keys.IMAGE][i][:, :, w:] == 0).all()
        assert torch.equal(batch[keys.SEG_GT][i, :h, :w], sample[keys.SEG_GT].long())
        assert (batch[keys.SEG_GT][i][h:] == SEG_IGNORE).all() and (batch[keys.SEG_GT][i][:, w:] == SEG_IGNORE).all()
        count = len(sample[keys.GT_BOXES])
        assert batch[keys.GT_VALID][i].sum() == count and (batch[keys.GT_LABELS][i, count:] == -1).all()
        assert (batch[keys.GT_BOXES][i, count:] == 0).all()
        assert torch.equal(batch[keys.GT_BOXES][i, :count], sample[keys.GT_BOXES])
        assert torch.equal(batch[keys.POINTS][i], sample[keys.POINTS])


def test_collate_rejects_inconsistent_samples(make_dataset):
    dataset = make_dataset()
    small = make_dataset(num_points=100)[1]
    with pytest.raises(ValueError, match="same number of points"):
        collate_scenes([dataset[0], small])
    with pytest.raises(ValueError, match="empty"):
        collate_scenes([])
    broken = dict(dataset[0])
    del broken[keys.CALIB_K]
    with pytest.raises(ValueError, match=r"scene 000001 lacks the key\(s\) \['calib_K'\]"):
        collate_scenes([broken])


def test_two_workers_give_the_same_batches_as_the_main_process(sunrgbd_mini: Path, point_cache: Path):
    def batches(workers: int) -> list[dict]:
        module = SUNRGBDDataModule(sunrgbd_mini, num_points=2000, batch_size=1, num_workers=workers, seed=5,
                                   point_cache_dir=point_cache, persistent_workers=True)
        module.setup("fit")
        loader = module.train_dataloader()
        return list(loader) + list(loader)  # two epochs (the sampler counts the passes)

    main, workers = batches(0), batches(2)
    assert len(main) == len(workers) == 4
    for a, b in zip(main, workers):
        assert a[keys.SCENE_ID] == b[keys.SCENE_ID]
        for key in keys.DATA_KEYS[:-1]:
            assert torch.equal(a[key], b[key]), key
    assert not torch.equal(main[0][keys.POINTS], main[2 if main[2][keys.SCENE_ID] == main[0][keys.SCENE_ID]
                                                      else 3][keys.POINTS])


# -- the DataModule -----------------------------------------------------------------------------
def test_datamodule_setup_reports_missing_files(writable_mini: Path, tmp_path: Path):
    with pytest.raises(DataError, match="root folder does not exist"):
        SUNRGBDDataModule(tmp_path / "nowhere").setup("fit")
    (writable_mini / "val_data_idx.txt").unlink()
    with pytest.raises(DataError, match=r"val_data_idx.txt: the val split file is missing"):
        SUNRGBDDataModule(writable_mini).setup("fit")
    with pytest.raises(RuntimeError, match="setup"):
        SUNRGBDDataModule(writable_mini).train_dataloader()


def test_datamodule_loaders(sunrgbd_mini: Path, point_cache: Path):
    module = SUNRGBDDataModule(sunrgbd_mini, num_points=1000, batch_size=2, num_workers=0, seed=0,
                               point_cache_dir=point_cache, augmentation={"photometric": False},
                               eval_short_side=512, pad_multiple=64)
    module.setup("fit")
    train = next(iter(module.train_dataloader()))
    assert train[keys.POINTS].shape == (2, 1000, 4) and sorted(train[keys.SCENE_ID]) == ["000001", "000002"]
    assert train[keys.IMAGE].shape[2] % 64 == 0
    val = next(iter(module.val_dataloader()))
    assert val[keys.SCENE_ID] == ["000003", "000004"] and val[keys.IMAGE_SIZE][:, 0].tolist() == [512, 512]
    module.setup("test")
    test = next(iter(module.test_dataloader()))
    assert torch.equal(test[keys.POINTS], val[keys.POINTS])
    # The paper's 5 evaluations: another sampling seed, other points; the same seed, the same points.
    module.set_sampling_seed(1)
    reseeded = next(iter(module.val_dataloader()))
    assert not torch.equal(reseeded[keys.POINTS], val[keys.POINTS])
    fresh = SUNRGBDDataModule(sunrgbd_mini, num_points=1000, batch_size=2, point_cache_dir=point_cache,
                              eval_short_side=512, pad_multiple=64, sampling_seed=1, num_workers=0)
    fresh.setup("validate")
    assert torch.equal(next(iter(fresh.val_dataloader()))[keys.POINTS], reseeded[keys.POINTS])
    # seed=None takes torch's seed, so pl.seed_everything decides the training randomness.
    torch.manual_seed(1234)
    unseeded = SUNRGBDDataModule(sunrgbd_mini, point_cache_dir=point_cache)
    unseeded.setup("fit")
    assert unseeded.datasets["train"].seed == 1234 and unseeded.datasets["val"].sampling_seed == 0



def test_a_last_training_batch_of_one_scene_is_dropped(writable_mini: Path, point_cache: Path):
    """DeepLabV3+'s image pooling cannot train BatchNorm on one image: SUN RGB-D's 5,285 training
    scenes at batch size 2 or 4 would end every epoch in a ValueError."""
    assert drops_a_single_scene(5285, 4) and drops_a_single_scene(5285, 2) and not drops_a_single_scene(5285, 8)
    assert not drops_a_single_scene(7, 1) and not drops_a_single_scene(6, 4) and not drops_a_single_scene(0, 2)
    (writable_mini / "train_data_idx.txt").write_text("1\n2\n3\n")  # 3 training scenes
    (writable_mini / "val_data_idx.txt").write_text("4\n")
    module = SUNRGBDDataModule(writable_mini, num_points=500, batch_size=2, num_workers=0, seed=0,
                               point_cache_dir=point_cache, augmentation={"photometric": False}, pad_multiple=64)
    module.setup("fit")
    loader = module.train_dataloader()
    assert len(loader) == 1
    batches = [batch[keys.SCENE_ID] for batch in loader]
    assert len(batches) == 1 and len(batches[0]) == 2  # the shuffled third scene waits for another epoch
    assert len(module.val_dataloader()) == 1  # evaluation keeps every scene, a batch of one included
    module.batch_size = 3
    assert len(module.train_dataloader()) == 1  # no remainder, nothing dropped
    module.batch_size = 1
    assert len(module.train_dataloader()) == 3


def test_an_evaluation_can_read_the_train_split_unaugmented(sunrgbd_mini: Path, point_cache: Path):
    """eval.split=train: the training scenes as val is loaded (native size, seeded points, no
    augmentation), reproducible per sampling seed; an unknown split is refused, not read as val."""
    module = SUNRGBDDataModule(sunrgbd_mini, num_points=1000, batch_size=2, num_workers=0, seed=0,
                               point_cache_dir=point_cache, eval_short_side=512, pad_multiple=64)
    module.setup("validate")
    first = next(iter(module.evaluation_dataloader("train")))
    again = next(iter(module.evaluation_dataloader("train")))
    assert first[keys.SCENE_ID] == ["000001", "000002"]   # in order, not shuffled
    assert first[keys.IMAGE_SIZE][:, 0].tolist() == [512, 512]   # eval_short_side, not the training range
    assert torch.equal(first[keys.POINTS], again[keys.POINTS]) and torch.equal(first[keys.IMAGE], again[keys.IMAGE])
    module.set_sampling_seed(1)
    assert not torch.equal(next(iter(module.evaluation_dataloader("train")))[keys.POINTS], first[keys.POINTS])
    assert next(iter(module.evaluation_dataloader("test")))[keys.SCENE_ID] == ["000003", "000004"]
    with pytest.raises(ValueError, match="unknown evaluation split 'trian': one of val, test, train"):
        module.evaluation_dataloader("trian")


def test_an_evaluation_reads_any_lightning_style_datamodule():
    """evaluate_once also takes DataModules that are not mtc's (scripts/cascade_timing's prepared
    batches): their val loader for val; a split they cannot give is an error, never val instead."""
    from mtc.engine.evaluate import evaluation_loader

    class ValOnly:
        def val_dataloader(self):
            return ["batch"]

    assert evaluation_loader(ValOnly(), "val") == ["batch"]
    with pytest.raises(ValueError, match="ValOnly has no evaluation_dataloader nor train_dataloader"):
        evaluation_loader(ValOnly(), "train")

class _Recorder(pl.LightningModule):
    """Records what every training step sees."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[int, str, torch.Tensor]] = []

    def training_step(self, batch, batch_index):
        for scene_id, points in zip(batch[keys.SCENE_ID], batch[keys.POINTS]):
            self.seen.append((self.current_epoch, scene_id, points.clone()))
        return self.weight.sum() * 0

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_lightning_sets_the_epoch_of_the_training_randomness(sunrgbd_mini: Path, point_cache: Path):
    module = SUNRGBDDataModule(sunrgbd_mini, num_points=500, batch_size=1, num_workers=0, seed=11,
                               point_cache_dir=point_cache)
    recorder = _Recorder()
    trainer = pl.Trainer(max_epochs=3, limit_val_batches=0, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, accelerator="cpu")
    trainer.fit(recorder, datamodule=module)
    dataset = module.datasets["train"]
    assert sorted({epoch for epoch, _, _ in recorder.seen}) == [0, 1, 2]
    by_scene: dict[str, list[torch.Tensor]] = {}
    for epoch, scene_id, points in recorder.seen:
        expected = dataset.prepare(dataset.scene_ids.index(scene_id), epoch).sample[keys.POINTS]
        assert torch.equal(points, expected), (epoch, scene_id)
        by_scene.setdefault(scene_id, []).append(points)
    for scene_points in by_scene.values():
        assert not torch.equal(scene_points[0], scene_points[1])


def test_samples_are_identical_with_and_without_the_scene_cache(tmp_path, sunrgbd_mini):
    """The cache only saves time: a dataset over cached scenes yields bit-identical samples."""
    import shutil

    from mtc.data.dataset import SUNRGBDDataset
    from mtc.data.tools import cache_dataset

    root = tmp_path / "mini"
    shutil.copytree(sunrgbd_mini, root)
    for path in [root, *root.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    kwargs = dict(split="train", num_points=2048, train=True,
                  augmentation={"short_side_range": [480, 600]}, seed=3)
    before = SUNRGBDDataset(root, **kwargs)[0]
    assert cache_dataset(root, workers=1) == 0
    after = SUNRGBDDataset(root, **kwargs)[0]
    assert before.keys() == after.keys()
    for key, value in before.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, after[key]), key
        else:
            assert value == after[key], key


def test_a_data_error_keeps_its_scene_and_file_across_processes():
    """The mtc-data pools pickle errors back to the parent: what they name must survive the trip."""
    import pickle

    error = pickle.loads(pickle.dumps(DataError("image file is missing", scene_id="000099", path="a/b.jpg")))
    assert (error.scene_id, error.path, error.reason) == ("000099", Path("a/b.jpg"), "image file is missing")
    assert str(error) == "scene 000099: a/b.jpg: image file is missing"


def test_a_message_names_the_first_five_of_many():
    from mtc.data.errors import first_few

    assert first_few(range(3)) == "0, 1, 2" and first_few(range(5)) == "0, 1, 2, 3, 4"
    assert first_few(range(7)) == "0, 1, 2, 3, 4 and 2 more"
    assert first_few(["a: x", "b: y"] * 4, separator="; ", noun="scenes") == "a: x; b: y; a: x; b: y; a: x and 3 more scenes"

"""Painting (mtc.engine.paint, mtc-paint): 2D probabilities -> painter cache -> painted points.

The fixture is a synthetic dataset of two image sizes (96x128 and 64x96), so batches mix padded
sizes. Two fake stages with predictable outputs check the whole chain paint -> cache -> dataset:
one whose probabilities are the one-hot 2D GT (scene contents must land on the right scene and
pixels), one whose probabilities are an affine function of the pixel position (exact geometry of
crop and resize). A small real Painter checks that the maps do not depend on the batch size.
"""

from __future__ import annotations

import importlib.util
import os
import shlex
import shutil
import string
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import scipy.io
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf
from torch import nn

from mtc.cli import paint as cli
from mtc.engine import paint as painting_engine
from mtc.data import batch as keys
from mtc.data.classes import NUM_SEG_CLASSES, SEG_CLASS_NAMES
from mtc.data.collate import collate_scenes
from mtc.data.datamodule import SUNRGBDDataModule
from mtc.data.errors import DataError
from mtc.data.painter_cache import PainterCache, stored_shape
from mtc.data.synth import generate_dataset
from mtc.data.synth.writer import SUBDIRS
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.data.transforms import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, ImageResize
from mtc.engine.paint import _scene_probabilities, paint
from mtc.models.deeplab import build_deeplabv3plus
from mtc.models.painter import Painter

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("single_torch_thread")

SPLIT_SCENES = {"train": ["000001", "000002", "000004", "000005"], "val": ["000003", "000006"]}
NATIVE_HW = {"000001": (96, 128), "000002": (96, 128), "000003": (96, 128),
             "000004": (64, 96), "000005": (64, 96), "000006": (64, 96)}
EXTENSIONS = {"image": "jpg", "depth": "mat", "calib": "txt", "label": "txt", "label_v1": "txt"}
# The one-hot fake: label k -> one-hot k; ignore (255) -> uniform.
LOOKUP = np.full((256, NUM_SEG_CLASSES), 1.0 / NUM_SEG_CLASSES, dtype=np.float32)
LOOKUP[:NUM_SEG_CLASSES] = np.eye(NUM_SEG_CLASSES, dtype=np.float32)
QUANTUM = 0.5 / 255  # uint8 storage error


# -- fixtures -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mixed_root(tmp_path_factory) -> Path:
    """Scenes 1-3 at 96x128 (1, 2 train; 3 val) and 4-6 at 64x96 (4, 5 train; 6 val), one dataset."""
    base = tmp_path_factory.mktemp("paint_data")
    parts = [(base / "large", 3, 96, 128), (base / "small", 4, 64, 96)]
    root = base / "sunrgbd_trainval"
    for sub in SUBDIRS:
        (root / sub).mkdir(parents=True)
    number = 0
    for folder, seed, height, width in parts:
        generate_dataset(folder, 2, 1, seed=seed, height=height, width=width)
        for source_number in range(1, 4):
            number += 1
            for sub, extension in EXTENSIONS.items():
                shutil.copy(folder / sub / f"{source_number:06d}.{extension}", root / sub / f"{number:06d}.{extension}")
    for split, scenes in SPLIT_SCENES.items():
        (root / f"{split}_data_idx.txt").write_text("".join(f"{int(s)}\n" for s in scenes))
    return root


def datamodule(root: Path, **kwargs) -> SUNRGBDDataModule:
    # The default (paper) training augmentation stays on: painting must not use it.
    kwargs = {"num_points": 2000, "batch_size": 2, "num_workers": 0, "point_cache_dir": root.parent / "points",
              **kwargs}
    return SUNRGBDDataModule(root, **kwargs)


class GroundTruthStage(nn.Module):
    """Probabilities = LOOKUP of the batch's seg_gt; records what it saw."""

    def __init__(self, class_names=SEG_CLASS_NAMES):
        super().__init__()
        self.class_names = tuple(class_names)
        self.output_head = "dl3"
        self.heads: list = []
        self.modes: list[bool] = []
        self.seen: dict[str, torch.Tensor] = {}

    def forward(self, batch: dict) -> dict:
        self.modes.append(self.training)
        for i, scene_id in enumerate(batch[keys.SCENE_ID]):
            height, width = batch[keys.IMAGE_SIZE][i].tolist()
            self.seen[scene_id] = batch[keys.IMAGE][i, :, :height, :width].clone()
        probs = torch.from_numpy(LOOKUP[:, :len(self.class_names)].copy())[batch[keys.SEG_GT]]
        return {"fake_probs": probs.permute(0, 3, 1, 2)}

    def probabilities(self, batch: dict, head: str | None = None) -> torch.Tensor:
        self.heads.append(head)
        return batch["fake_probs"]


class PositionStage(nn.Module):
    """Probabilities affine in the normalised position x = (u + 0.5) / w, y = (v + 0.5) / h of each
    scene's own (unpadded) image: (x / 2, y / 2, 1 - x / 2 - y / 2). Resizing keeps x and y of a
    point (pixel-centre convention), so at a native pixel the painted values are known exactly."""

    class_names = ("x", "y", "rest")

    def forward(self, batch: dict) -> dict:
        count, _, height, width = batch[keys.IMAGE].shape
        sizes = batch[keys.IMAGE_SIZE].float()
        x = ((torch.arange(width) + 0.5)[None, None, :] / sizes[:, 1, None, None]).expand(count, height, width)
        y = ((torch.arange(height) + 0.5)[None, :, None] / sizes[:, 0, None, None]).expand(count, height, width)
        x, y = x.clamp(0, 1) / 2, y.clamp(0, 1) / 2  # the padding (x > 1) is cropped away anyway
        return {"position_probs": torch.stack([x, y, 1 - x - y], 1)}

    def probabilities(self, batch: dict, head: str | None = None) -> torch.Tensor:
        return batch["position_probs"]


def position_expected(native_pixels: np.ndarray, native_hw: tuple[int, int]) -> np.ndarray:
    x = (native_pixels[:, 0] + 0.5) / native_hw[1] / 2
    y = (native_pixels[:, 1] + 0.5) / native_hw[0] / 2
    return np.stack([x, y, 1 - x - y], 1)


def painted_samples(root: Path, cache: Path, channels: int, **kwargs):
    """Every scene's PreparedSample read with the cache: val unaugmented, train augmented (the
    points are painted from their native pixels before augmentation)."""
    module = datamodule(root, painter_cache_dir=cache, painter_channels=channels, **kwargs)
    for split in SPLIT_SCENES:
        dataset = module._dataset(split, train=split == "train")
        for index in range(len(dataset)):
            yield dataset.prepare(index, epoch=1)


def stored_maps(cache: Path) -> dict[str, np.ndarray]:
    reader = PainterCache(cache)
    return {scene: reader.read_map(scene, NATIVE_HW[scene]) for scene in NATIVE_HW}


# -- the chain: paint -> cache -> painted points --------------------------------------------------
@pytest.mark.parametrize("eval_short_side, radius", [(None, 6), (72, 9)])
def test_one_hot_gt_paints_every_point_with_its_own_label(mixed_root, tmp_path, eval_short_side, radius):
    cache = tmp_path / "cache"
    report = paint(GroundTruthStage(), datamodule(mixed_root, eval_short_side=eval_short_side), cache,
                   batch_size=3, progress=False)
    assert {s: (r.written, r.skipped, r.scenes) for s, r in report.splits.items()} == \
        {"train": (4, 0, 4), "val": (2, 0, 2)}
    assert report.cache_dir == cache and report.num_channels == NUM_SEG_CLASSES
    assert PainterCache(cache).channel_names == list(SEG_CLASS_NAMES)
    # A point's stored value mixes native pixels within `radius` (x4 cells, bilinear, resize), so
    # where the GT is uniform over that neighbourhood it must be the label's one-hot exactly.
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    checked, labels = 0, set()
    for prepared in painted_samples(mixed_root, cache, NUM_SEG_CLASSES, eval_short_side=eval_short_side):
        seg = prepared.scene.seg_gt
        uniform = cv2.erode(seg, kernel) == cv2.dilate(seg, kernel)
        height, width = seg.shape
        col = np.clip(np.rint(prepared.native_pixels[:, 0]).astype(int), 0, width - 1)
        row = np.clip(np.rint(prepared.native_pixels[:, 1]).astype(int), 0, height - 1)
        inside = uniform[row, col]
        painted = prepared.sample[keys.POINTS][:, 4:].numpy()
        assert painted.shape == (2000, NUM_SEG_CLASSES)
        np.testing.assert_allclose(painted.sum(1), 1, atol=NUM_SEG_CLASSES * QUANTUM)
        np.testing.assert_allclose(painted[inside], LOOKUP[seg[row, col]][inside], atol=QUANTUM + 1e-6)
        checked += int(inside.sum())
        labels |= set(np.unique(seg[row, col][inside]).tolist())
    assert checked > 3000
    assert len(labels - {0, 255}) >= 2  # objects, not only background


def test_native_maps_are_stored_exactly(mixed_root, tmp_path):
    """At native resolution the written map is the stage's map: its x4 area average, quantised."""
    cache = tmp_path / "cache"
    paint(GroundTruthStage(), datamodule(mixed_root), cache, progress=False)
    reader = SUNRGBDReader(mixed_root, cache_dir=mixed_root.parent / "points")
    for scene, stored in stored_maps(cache).items():
        seg = reader.read_scene(scene, with_maps=True).seg_gt
        native = LOOKUP[seg]  # (H, W, C)
        h, w = stored_shape(seg.shape, 4)
        expected = np.stack([cv2.resize(np.ascontiguousarray(native[:, :, c]), (w, h), interpolation=cv2.INTER_AREA)
                             for c in range(NUM_SEG_CLASSES)])
        assert stored.shape == (NUM_SEG_CLASSES, h, w) and stored.dtype == np.uint8
        assert np.abs(stored.astype(int) - np.rint(expected * 255).astype(int)).max() <= 1, scene


def test_ground_truth_painting_script_paints_the_one_hot_masks(mixed_root, tmp_path, capsys):
    """scripts/paint_ground_truth.py (mtc.engine.paint.GroundTruthPainter) writes exactly the maps of
    the one-hot fake the chain tests above check, and refuses a folder another source painted."""
    spec = importlib.util.spec_from_file_location("paint_ground_truth", REPO / "scripts" / "paint_ground_truth.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    reference = tmp_path / "reference"
    paint(GroundTruthStage(), datamodule(mixed_root), reference, progress=False)
    out = tmp_path / "ground_truth"
    assert script.main([str(mixed_root), "--out", str(out), "--workers", "0"]) == 0
    printed = capsys.readouterr().out
    assert "train: 4 written" in printed and "val: 2 written" in printed
    assert f"data.painter_cache_dir={out} data.painter_channels={NUM_SEG_CLASSES}" in printed
    assert PainterCache(out).channel_names == list(SEG_CLASS_NAMES)
    for scene, stored in stored_maps(out).items():
        np.testing.assert_array_equal(stored, stored_maps(reference)[scene], err_msg=scene)
    assert script.main([str(mixed_root), "--out", str(reference), "--workers", "0"]) == 1
    assert "reference/meta.json: the cache was painted by" in capsys.readouterr().err
    with pytest.warns(UserWarning, match="removed its 6 maps, repainting"):  # --overwrite says what it replaced
        assert script.main([str(mixed_root), "--out", str(reference), "--workers", "0", "--overwrite"]) == 0
    assert "train: 4 written" in capsys.readouterr().out
    # The masks follow the labels, which the per-map digests do not cover: a relabelled scene's
    # folder is refused, not kept with its old masks ("0 written, 6 skipped" before).
    label = sorted((mixed_root / "label").glob("*.txt"))[0]
    text = label.read_text()
    name, rest = text.split(" ", 1)
    try:
        label.write_text(("sofa" if name != "sofa" else "bed") + " " + rest)
        assert script.main([str(mixed_root), "--out", str(out), "--workers", "0"]) == 1
        assert "ground_truth/meta.json: the cache was painted by" in capsys.readouterr().err
    finally:
        label.write_text(text)  # the dataset is the module's


def test_resized_batches_go_back_to_the_native_pixels(mixed_root, tmp_path):
    """Batch images 4x smaller than native (24x32, 24x36): the positions painted onto the points
    are those of their native pixels (crop to image_size, pixel-centre resize back)."""
    cache = tmp_path / "cache"
    stage = PositionStage()
    paint(stage, datamodule(mixed_root, eval_short_side=24), cache, batch_size=4, progress=False)
    margin = 8  # native pixels: inside it no resize or map cell is clamped at the border
    checked = 0
    for prepared in painted_samples(mixed_root, cache, 3, eval_short_side=24):
        native_hw = prepared.scene.seg_gt.shape
        painted = prepared.sample[keys.POINTS][:, 4:].numpy()
        expected = position_expected(prepared.native_pixels, native_hw)
        u, v = prepared.native_pixels.T
        interior = (u >= margin) & (u <= native_hw[1] - 1 - margin) & (v >= margin) & (v <= native_hw[0] - 1 - margin)
        np.testing.assert_allclose(painted[interior], expected[interior], atol=QUANTUM + 1e-4)
        np.testing.assert_allclose(painted, expected, atol=0.03)  # border: clamped by half a batch pixel
        checked += int(interior.sum())
    assert checked > 5000


@pytest.mark.parametrize("source_hw, target_hw", [((24, 32), (96, 128)), ((30, 41), (96, 128)),
                                                  ((72, 96), (96, 128)), ((100, 133), (64, 96))])
def test_scene_resize_is_cv2_bilinear_after_the_crop(source_hw, target_hw):
    rng = np.random.default_rng(0)
    padded = torch.from_numpy(rng.random((5, source_hw[0] + 7, source_hw[1] + 13)).astype(np.float32))
    out = _scene_probabilities(padded, source_hw, target_hw)
    crop = np.ascontiguousarray(padded[:, :source_hw[0], :source_hw[1]].numpy().transpose(1, 2, 0))
    resize = ImageResize(source_hw, target_hw)
    reference = np.concatenate([resize.apply_image(np.ascontiguousarray(crop[:, :, c:c + 1])).reshape(*target_hw, -1)
                                for c in range(5)], axis=2).transpose(2, 0, 1)
    assert out.shape == (5, *target_hw) and out.dtype == np.float32
    np.testing.assert_allclose(out, reference, atol=2e-5)
    same = _scene_probabilities(padded, source_hw, source_hw)
    np.testing.assert_array_equal(same, padded[:, :source_hw[0], :source_hw[1]].numpy())


def test_train_split_is_painted_without_augmentation_in_eval_mode(mixed_root, tmp_path):
    stage = GroundTruthStage()
    stage.train()
    paint(stage, datamodule(mixed_root), tmp_path / "cache", splits=["train"], head="aux", progress=False)
    assert sorted(stage.seen) == SPLIT_SCENES["train"]
    assert set(stage.heads) == {"aux"} and stage.modes and not any(stage.modes)
    assert stage.training  # mode restored
    reader = SUNRGBDReader(mixed_root)
    mean, std = np.array(IMAGENET_MEAN_RGB), np.array(IMAGENET_STD_RGB)
    for scene, image in stage.seen.items():
        native = (reader.read_image(scene).astype(np.float64) - mean) / std  # not flipped, resized, recoloured
        assert tuple(image.shape[1:]) == NATIVE_HW[scene]
        np.testing.assert_allclose(image[:3].numpy().transpose(1, 2, 0), native, atol=1e-4)
    assert not (tmp_path / "cache" / "probs" / "000003.npz").exists()  # val not asked for


# -- resuming, mismatching caches, bad arguments --------------------------------------------------
def test_resume_skips_painted_scenes_and_overwrite_repaints(mixed_root, tmp_path):
    cache = tmp_path / "cache"
    module = datamodule(mixed_root)
    paint(GroundTruthStage(), module, cache, progress=False)
    before = stored_maps(cache)
    (cache / "probs" / "000004.npz").unlink()
    (cache / "probs" / "000006.npz").unlink()
    stage = GroundTruthStage()
    report = paint(stage, module, cache, progress=False)
    assert {s: (r.written, r.skipped) for s, r in report.splits.items()} == {"train": (1, 3), "val": (1, 1)}
    assert sorted(stage.seen) == ["000004", "000006"]  # the others were not even loaded
    after = stored_maps(cache)
    for scene in NATIVE_HW:
        np.testing.assert_array_equal(after[scene], before[scene])
    report = paint(GroundTruthStage(), module, cache, overwrite=True, progress=True)
    assert (report.written, report.skipped) == (6, 0)
    assert any("total: 6 written, 0 skipped" in line for line in report.lines())


def test_a_map_of_another_image_is_refused_and_repainted(mixed_root, tmp_path):
    """A cache reused over a dataset whose image changed but kept its size (a regenerated synthetic
    set, a re-conversion): the reader refuses the map, and painting again repaints that scene only."""
    from mtc.data.dataset import SUNRGBDDataset

    root = tmp_path / "sunrgbd_trainval"
    shutil.copytree(mixed_root, root)
    cache = tmp_path / "cache"
    paint(GroundTruthStage(), datamodule(root), cache, progress=False)
    dataset = SUNRGBDDataset(root, scene_ids=["000001", "000002"], num_points=500, painter_cache_dir=cache)
    assert dataset[1]["points"].shape == (500, 4 + NUM_SEG_CLASSES)
    shutil.copy(root / "image" / "000001.jpg", root / "image" / "000002.jpg")  # same 96 x 128 size
    with pytest.raises(DataError, match="predicted from another image") as info:
        dataset[1]
    assert "scene 000002" in str(info.value) and "probs/000002.npz" in str(info.value)
    assert dataset[0]["points"].shape == (500, 4 + NUM_SEG_CLASSES)  # the untouched scene still reads
    # A dataset built now spot-checks its first and last scenes' maps: refused before any loading.
    with pytest.raises(DataError, match="scene 000002: .*probs/000002.npz: the painter cache's map of this "
                                        "train scene was predicted from another image: .*mtc-paint"):
        SUNRGBDDataset(root, scene_ids=["000001", "000002"], num_points=500, painter_cache_dir=cache)
    stage = GroundTruthStage()
    report = paint(stage, datamodule(root), cache, progress=False)
    assert sorted(stage.seen) == ["000002"] and (report.written, report.skipped) == (1, 5)
    assert dataset[1]["points"].shape == (500, 4 + NUM_SEG_CLASSES)
    SUNRGBDDataset(root, scene_ids=["000001", "000002"], num_points=500, painter_cache_dir=cache)


@pytest.mark.parametrize("changed, subject", [("depth", "depth file"), ("calib", "calibration")])
def test_a_map_of_other_depth_or_calibration_is_refused_and_repainted(mixed_root, tmp_path, changed, subject):
    """The Painter sees the depth too (the points projected with the calibration): a depth file or
    calibration edited in place, the image unchanged, used to keep its stale map."""
    from mtc.data.dataset import SUNRGBDDataset

    root = tmp_path / "sunrgbd_trainval"
    shutil.copytree(mixed_root, root)
    cache = tmp_path / "cache"
    paint(GroundTruthStage(), datamodule(root), cache, progress=False)
    dataset = SUNRGBDDataset(root, scene_ids=["000001", "000002"], num_points=500, painter_cache_dir=cache)
    if changed == "depth":
        points = scipy.io.loadmat(root / "depth" / "000002.mat")["instance"]
        scipy.io.savemat(root / "depth" / "000002.mat", {"instance": points[::2]})  # every other point
    else:
        calib = root / "calib" / "000002.txt"
        calib.write_text(calib.read_text() + "\n")  # the same matrices, another file
    with pytest.raises(DataError, match=f"predicted from another {subject}") as info:
        dataset[1]
    assert "scene 000002" in str(info.value) and "probs/000002.npz" in str(info.value)
    stage = GroundTruthStage()
    report = paint(stage, datamodule(root), cache, progress=False)
    assert sorted(stage.seen) == ["000002"] and (report.written, report.skipped) == (1, 5)
    assert dataset[1]["points"].shape == (500, 4 + NUM_SEG_CLASSES)


def test_a_painted_dataset_with_unpainted_scenes_fails_when_built(mixed_root, tmp_path):
    """Before any loading: a gap found by a loader worker would stop a training mid-epoch."""
    from mtc.data.dataset import SUNRGBDDataset

    cache = tmp_path / "cache"
    paint(GroundTruthStage(), datamodule(mixed_root), cache, progress=False)
    (cache / "probs" / "000006.npz").unlink()
    assert len(SUNRGBDDataset(mixed_root, "train", painter_cache_dir=cache)) == 4
    with pytest.raises(DataError, match=r"no map for 1 of the 2 val scenes \(000006\): paint them") as info:
        SUNRGBDDataset(mixed_root, "val", painter_cache_dir=cache)
    assert str(cache) in str(info.value)


def test_scene_ids_paint_only_those_scenes_of_the_splits(mixed_root, tmp_path):
    module = datamodule(mixed_root)
    paint(GroundTruthStage(), module, tmp_path / "all", progress=False)
    stage = GroundTruthStage()
    report = paint(stage, module, tmp_path / "fold", splits="train", scene_ids=["4", "000002"], progress=False)
    assert sorted(stage.seen) == ["000002", "000004"]  # the others were not even loaded
    assert (report.splits["train"].scenes, report.written, report.skipped) == (2, 2, 0)
    assert sorted(p.stem for p in (tmp_path / "fold" / "probs").glob("*.npz")) == ["000002", "000004"]
    every = PainterCache(tmp_path / "all")
    for scene in ("000002", "000004"):
        np.testing.assert_array_equal(PainterCache(tmp_path / "fold").read_map(scene, NATIVE_HW[scene]),
                                      every.read_map(scene, NATIVE_HW[scene]))


def test_loader_workers_give_the_same_maps(mixed_root, tmp_path):
    paint(GroundTruthStage(), datamodule(mixed_root, eval_short_side=72), tmp_path / "w0", progress=False)
    paint(GroundTruthStage(), datamodule(mixed_root, eval_short_side=72, num_workers=2), tmp_path / "w2",
          batch_size=3, progress=False)
    serial, parallel = stored_maps(tmp_path / "w0"), stored_maps(tmp_path / "w2")
    for scene in NATIVE_HW:
        np.testing.assert_array_equal(serial[scene], parallel[scene])


def test_a_cache_of_other_channels_names_or_source_is_refused(mixed_root, tmp_path):
    cache = tmp_path / "cache"
    module = datamodule(mixed_root)
    paint(GroundTruthStage(), module, cache, splits="val", progress=False)
    with pytest.raises(DataError, match="num_channels") as error:
        paint(PositionStage(), module, cache, progress=False)
    assert str(cache) in str(error.value)
    renamed = GroundTruthStage(class_names=("void",) + SEG_CLASS_NAMES[1:])
    with pytest.raises(DataError, match="channel_names") as error:
        paint(renamed, module, cache, progress=False)
    assert str(cache) in str(error.value)
    with pytest.raises(DataError, match="painted by") as error:
        paint(GroundTruthStage(), module, cache, source="another network", progress=False)
    assert str(cache) in str(error.value)
    with pytest.warns(UserWarning, match="painted by"):
        report = paint(GroundTruthStage(), module, cache, source="another network", overwrite=True, progress=False)
    assert report.written == 6 and meta_source(cache) == "another network at native size"
    # A partial repaint by another network: the other split's old maps go with the old source. The
    # folder kept the old source and mixed both; a plain paint of the new network was then refused.
    with pytest.warns(UserWarning, match="removed its 6 maps"):
        paint(GroundTruthStage(), module, cache, splits="val", source="a third", overwrite=True, progress=False)
    assert meta_source(cache) == "a third at native size" and sorted(p.stem for p in (cache / "probs").glob("*.npz")) == \
        SPLIT_SCENES["val"]
    report = paint(GroundTruthStage(), module, cache, source="a third", progress=False)
    assert (report.written, report.skipped) == (4, 2)


def hold_painting_lock(cache: Path) -> subprocess.Popen:
    """Another process holding ``cache``'s painting lock until killed."""
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mtc.data.painter_cache import painting_lock; "
         "lock = painting_lock(sys.argv[1]); lock.__enter__(); print('held', flush=True); time.sleep(600)", str(cache)],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def paint_in_thread(*args, **kwargs):
    """paint(*args, **kwargs) on a thread: (the thread, {"report": ..., "error": ...} once it ends)."""
    import threading
    import warnings

    outcome = {}

    def run():
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                outcome["report"] = paint(*args, **kwargs)
            outcome["warnings"] = [str(w.message) for w in caught]
        except Exception as error:  # noqa: BLE001 - handed to the test
            outcome["error"] = error

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, outcome


def test_a_second_painter_of_a_folder_waits_for_the_first(mixed_root, tmp_path, monkeypatch, caplog):
    """Two painters of one folder each cleared or filled it under their own source, and it ended
    with both networks' maps. The second now waits, then finds the folder as the first left it; a
    killed painter's lock goes with its process."""
    from mtc.data import painter_cache

    monkeypatch.setattr(painter_cache, "LOCK_POLL_SECONDS", 0.05)
    cache = tmp_path / "cache"
    module = datamodule(mixed_root)
    paint(GroundTruthStage(), module, cache, progress=False)
    holder = hold_painting_lock(cache)
    try:
        with caplog.at_level("WARNING", logger="mtc.data.painter_cache"):
            thread, outcome = paint_in_thread(GroundTruthStage(), module, cache, source="another network",
                                              overwrite=True, progress=False)
            thread.join(timeout=1.0)
        assert thread.is_alive() and not outcome  # waiting, the first painter's maps untouched
        assert f"is being painted by process {holder.pid} on " in caplog.text
        assert "if that process hangs, stop it, or paint another folder (mtc-paint's paint.out" in caplog.text
        assert len(list((cache / "probs").glob("*.npz"))) == 6 and meta_source(cache).startswith("GroundTruthStage")
    finally:
        holder.kill()
        holder.wait()
    thread.join(timeout=60)
    assert not thread.is_alive() and "error" not in outcome
    assert outcome["report"].written == 6 and meta_source(cache) == "another network at native size"
    assert any("removed its 6 maps" in message for message in outcome["warnings"])


def test_painters_of_one_source_share_a_folder_one_after_the_other(mixed_root, tmp_path, monkeypatch):
    """Jobs of one sweep with one painter.ckpt paint one folder: the second skips what the first painted."""
    from mtc.data import painter_cache

    monkeypatch.setattr(painter_cache, "LOCK_POLL_SECONDS", 0.05)
    cache = tmp_path / "cache"
    module = datamodule(mixed_root)
    paint(GroundTruthStage(), module, cache, splits="val", progress=False)
    holder = hold_painting_lock(cache)
    thread, outcome = paint_in_thread(GroundTruthStage(), module, cache, progress=False)
    thread.join(timeout=0.5)
    assert thread.is_alive()
    holder.kill()
    holder.wait()
    thread.join(timeout=60)
    assert "error" not in outcome and (outcome["report"].written, outcome["report"].skipped) == (4, 2)


def test_clearing_a_runs_own_cache_keeps_the_lock_of_the_painter_holding_it(tmp_path):
    """A training clears its own cache (Painters retrained) under the lock. Removing the folder
    removed the lock file too, and a second painter then locked a new one beside the first."""
    import fcntl

    from mtc.data.painter_cache import LOCK_FILE
    from mtc.engine.pointpainting import PAINTED_MARKER, _fresh_cache

    cache = tmp_path / "painted"
    (cache / "probs").mkdir(parents=True)
    (cache / "probs" / "000001.npz").write_bytes(b"old map")
    (cache / PAINTED_MARKER).write_text("{}")
    holder = hold_painting_lock(cache)
    try:
        _fresh_cache(cache)
        assert [entry.name for entry in cache.iterdir()] == [LOCK_FILE]
        with open(cache / LOCK_FILE) as stream, pytest.raises(BlockingIOError):
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # still the holder's
    finally:
        holder.kill()
        holder.wait()


def test_a_folder_whose_lock_cannot_be_written_or_taken_paints_unlocked(tmp_path, monkeypatch, caplog):
    """A read-only cache folder (a finished cache) or a file system without locks (ENOLCK) paints
    without the lock, and says so, rather than failing; nothing is left registered as held. (The
    tests run as root, which a read-only folder does not stop: the refusal is simulated.)"""
    import builtins
    import errno
    import fcntl

    from mtc.data import painter_cache

    cache = tmp_path / "cache"
    cache.mkdir()
    key = os.path.abspath(cache)  # how painting_lock registers a folder it holds
    real_open = builtins.open

    def read_only_folder(path, *args, **kwargs):
        if Path(path).name == painter_cache.LOCK_FILE:
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    with monkeypatch.context() as patch, caplog.at_level("DEBUG", logger="mtc.data.painter_cache"):
        patch.setattr(builtins, "open", read_only_folder)
        with painter_cache.painting_lock(cache):
            assert key not in painter_cache._HELD_LOCKS
    assert "without a lock" in caplog.text and "cannot be written" in caplog.text
    assert not (cache / painter_cache.LOCK_FILE).exists()

    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    caplog.clear()
    with monkeypatch.context() as patch, caplog.at_level("WARNING", logger="mtc.data.painter_cache"):
        patch.setattr(fcntl, "flock", no_locks)
        with painter_cache.painting_lock(cache):
            assert key not in painter_cache._HELD_LOCKS
    assert f"painting {cache} without a lock: {cache / painter_cache.LOCK_FILE} cannot be locked" in caplog.text
    with painter_cache.painting_lock(cache):  # with locks back, the folder locks as any other
        assert painter_cache._HELD_LOCKS[key] == 1
    assert key not in painter_cache._HELD_LOCKS


def test_maps_painted_at_another_resolution_are_another_source(mixed_root, tmp_path):
    """mtc-train painter.ckpt=X paints at the cascade's eval_short_side, mtc-paint X at the
    checkpoint's: into one folder, maps of two sizes mixed unnoticed."""
    cache = tmp_path / "cache"
    paint(GroundTruthStage(), datamodule(mixed_root, eval_short_side=48), cache, splits="train",
          source="X", progress=False)
    assert meta_source(cache) == "X at short side 48"
    with pytest.raises(DataError, match="painted by 'X at short side 48', not by 'X at short side 64'"):
        paint(GroundTruthStage(), datamodule(mixed_root, eval_short_side=64), cache, splits="val",
              source="X", progress=False)
    # The depth channel's scale and the padding change the maps too: said where not the defaults.
    other = datamodule(mixed_root, eval_short_side=48, max_depth=10.0, pad_multiple=16)
    with pytest.raises(DataError, match="not by 'X at short side 48, depth scaled to 10 m, padded to multiples of 16'"):
        paint(GroundTruthStage(), other, cache, splits="val", source="X", progress=False)


def test_the_cache_the_configuration_reads_may_be_the_one_being_written(mixed_root, tmp_path):
    """A configuration that already names the (not yet existing) cache can paint it."""
    cache = tmp_path / "cache"
    module = datamodule(mixed_root, painter_cache_dir=cache, painter_channels=NUM_SEG_CLASSES)
    assert paint(GroundTruthStage(), module, cache, progress=False).written == 6
    assert module.painter_cache_dir == cache


@pytest.mark.parametrize("kwargs, error, match", [
    ({"splits": ["test"]}, ValueError, "unknown split"),
    ({"splits": []}, ValueError, "at least one"),
    ({"batch_size": 0}, ValueError, "batch_size"),
    ({"splits": ["train"], "scene_ids": ["1", "3", "6"]}, ValueError, r"2 scene\(s\) in none of the splits.*000003, 000006"),
    ({"scene_ids": ["scene-1"]}, ValueError, "integers"),
])
def test_bad_arguments_are_refused_before_writing(mixed_root, tmp_path, kwargs, error, match):
    with pytest.raises(error, match=match):
        paint(GroundTruthStage(), datamodule(mixed_root), tmp_path / "cache", progress=False, **kwargs)
    assert not (tmp_path / "cache").exists()


def test_bad_cache_folder_and_bad_stage_outputs_are_named(mixed_root, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(DataError, match="not a folder") as error:
        paint(GroundTruthStage(), datamodule(mixed_root), tmp_path / "file", progress=False)
    assert "file" in str(error.value)

    class Strided(PositionStage):
        def probabilities(self, batch, head=None):
            return batch["position_probs"][:, :, ::4, ::4]

    with pytest.raises(ValueError, match=r"\(B, C, H, W\).*000001"):
        paint(Strided(), datamodule(mixed_root), tmp_path / "cache", progress=False)

    class NotProbabilities(PositionStage):
        def probabilities(self, batch, head=None):
            return 0.5 * batch["position_probs"]

    with pytest.raises(ValueError, match="scene 000001: .*sum to 1"):
        paint(NotProbabilities(), datamodule(mixed_root), tmp_path / "cache2", progress=False)

    class NotFinite(PositionStage):
        def probabilities(self, batch, head=None):
            return batch["position_probs"] * torch.nan

    with pytest.raises(ValueError, match="scene 000001: .*NaN"):
        paint(NotFinite(), datamodule(mixed_root), tmp_path / "cache3", progress=False)
    with pytest.raises(DataError, match="does not exist"):
        paint(PositionStage(), datamodule(mixed_root.parent / "nowhere"), tmp_path / "cache4", progress=False)


# -- a real Painter: the maps do not depend on the batch size --------------------------------------
@pytest.fixture(scope="module")
def tiny_painter() -> Painter:
    torch.manual_seed(0)
    network = build_deeplabv3plus(18, 4, output_stride=8, channels=32, low_level_channels=16, aux_channels=32)
    generator = torch.Generator().manual_seed(1)
    for module in network.modules():
        if isinstance(module, nn.BatchNorm2d):  # non-trivial eval-mode statistics
            module.running_mean.copy_(torch.randn(module.num_features, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
    with torch.no_grad():  # confident predictions, so the maps vary over the image
        network.dl3_classifier[1].weight.mul_(300)
        network.aux_classifier[1].weight.mul_(300)
    return Painter(network).eval()


def test_real_painter_maps_do_not_depend_on_the_batch_size(mixed_root, tmp_path, tiny_painter):
    module = datamodule(mixed_root)
    paint(tiny_painter, module, tmp_path / "b1", batch_size=1, progress=False)
    paint(tiny_painter, module, tmp_path / "b3", batch_size=3, progress=False)  # mixes both image sizes
    paint(tiny_painter, module, tmp_path / "b3again", batch_size=3, progress=False)
    one, three, again = (stored_maps(tmp_path / name) for name in ("b1", "b3", "b3again"))
    for scene in NATIVE_HW:
        assert one[scene].std() > 5  # the maps are not near-constant: the comparison means something
        assert np.abs(one[scene].astype(int) - three[scene].astype(int)).max() <= 1, scene
        np.testing.assert_array_equal(three[scene], again[scene])  # deterministic
    assert meta_source(tmp_path / "b1") == "Painter head=dl3 at native size"

    # Why scenes are grouped by padded size: padded with a larger scene, a small one's output changes.
    dataset = module._dataset("train", train=False)
    large, small = dataset[0], dataset[2]
    with torch.no_grad():
        alone = tiny_painter.probabilities(tiny_painter.run(collate_scenes([small])))
        mixed = tiny_painter.probabilities(tiny_painter.run(collate_scenes([large, small])))
    assert (alone[0] - mixed[1, :, :64, :96]).abs().max() > 0.05


def meta_source(cache: Path) -> str:
    return PainterCache(cache).meta["source"]


# -- mtc-paint ------------------------------------------------------------------------------------
class FakeCascade(nn.Module):
    def __init__(self, **stages):
        super().__init__()
        self.stages = nn.ModuleDict(stages)


@pytest.fixture()
def fake_checkpoint(tmp_path) -> Path:
    path = tmp_path / "run7" / "checkpoints" / "last.ckpt"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"weights")
    return path


def patch_loading(monkeypatch, model, root: Path, calls: list | None = None):
    def load_model(path, overrides=None):
        if calls is not None:
            calls.append((Path(path), list(overrides or [])))
        return model, OmegaConf.create({"data": {"root": str(root)}})

    monkeypatch.setattr("mtc.engine.checkpoint.load_model", load_model)
    monkeypatch.setattr("mtc.engine.build.build_datamodule", lambda cfg: datamodule(Path(cfg.data.root)))


def test_cli_paints_a_cascade_painter_into_the_default_folder(mixed_root, fake_checkpoint, monkeypatch, capsys):
    stage, calls = GroundTruthStage(), []
    patch_loading(monkeypatch, FakeCascade(painter=stage, proposer=nn.Identity()), mixed_root, calls)
    assert cli.main([str(fake_checkpoint), "paint.device=cpu", "paint.batch_size=2", "data.eval_short_side=72"]) == 0
    assert calls == [(fake_checkpoint, ["data.eval_short_side=72"])]
    out = mixed_root / "mtc_painter" / "run7_last"
    assert sorted(p.stem for p in (out / "probs").glob("*.npz")) == sorted(NATIVE_HW)
    printed = capsys.readouterr().out
    assert f"data.painter_cache_dir={out} data.painter_channels=11" in printed
    assert "train: 4 written, 0 skipped of 4 scenes" in printed and "val: 2 written, 0 skipped of 2" in printed
    assert meta_source(out).startswith("mtc-paint last.ckpt sha256:") and meta_source(out).endswith("head=dl3 at native size")
    # Rerun: everything is skipped.
    assert cli.main([str(fake_checkpoint), f"paint.out={out}", "paint.device=cpu"]) == 0
    assert "total: 0 written, 6 skipped" in capsys.readouterr().out
    shutil.rmtree(out)


def test_cli_settings_reach_paint(mixed_root, fake_checkpoint, tmp_path, monkeypatch, capsys):
    stage = GroundTruthStage()
    patch_loading(monkeypatch, FakeCascade(painter=stage), mixed_root)
    out = tmp_path / "a=b cache"
    assert cli.main([str(fake_checkpoint), f"paint.out={out}", "paint.splits=val", "paint.head=dl3+aux",
                     "paint.device=cpu"]) == 0
    assert sorted(stage.seen) == SPLIT_SCENES["val"] and set(stage.heads) == {"dl3+aux"}
    printed = capsys.readouterr().out
    suggested = next(line for line in printed.splitlines() if "data.painter_cache_dir" in line)
    words = shlex.split(suggested)
    assert words[1] == "data.painter_channels=11"
    from hydra.core.override_parser.overrides_parser import OverridesParser
    assert OverridesParser.create().parse_override(words[0]).value() == str(out)  # quoted: '=' in the path
    assert meta_source(out).endswith("head=dl3+aux at native size")


def test_cli_finds_a_bare_painter_and_refuses_models_without_one(tiny_painter, monkeypatch, fake_checkpoint,
                                                                  mixed_root, capsys):
    assert painting_engine.find_painter(tiny_painter) is tiny_painter
    assert painting_engine.find_painter(FakeCascade(painter=tiny_painter)) is tiny_painter
    for model, message in [(FakeCascade(proposer=nn.Identity()), "stages ['proposer']"), (nn.Identity(), "Identity")]:
        patch_loading(monkeypatch, model, mixed_root)
        assert cli.main([str(fake_checkpoint)]) == 2
        error = capsys.readouterr().err
        assert "no Painter stage" in error and message in error and str(fake_checkpoint) in error
        assert "this run's Painter is" not in error
    # A painted cascade's run: its Painter's own checkpoint, beside the cascade's, is named.
    own = fake_checkpoint.parent.parent / "painter" / "checkpoints" / "last.ckpt"
    own.parent.mkdir(parents=True)
    own.write_bytes(b"weights")
    assert cli.main([str(fake_checkpoint)]) == 2
    assert f"; this run's Painter is {own}" in capsys.readouterr().err


def test_cli_exit_status_tells_a_refused_setting_from_a_data_error(tiny_painter, monkeypatch, fake_checkpoint,
                                                                  mixed_root, capsys):
    """2 for a setting the data module refuses (its --help says so; it was 1), 1 for a data error."""
    from mtc.data.errors import DataError
    from mtc.engine.build import ConfigError

    patch_loading(monkeypatch, tiny_painter, mixed_root)
    for error, status in ((ConfigError("data: num_points must be an integer >= 1, got -5"), 2),
                          (DataError("image file is missing", "000001"), 1)):
        def refuse(cfg, error=error):
            raise error
        monkeypatch.setattr("mtc.engine.build.build_datamodule", refuse)
        assert cli.main([str(fake_checkpoint), "paint.device=cpu"]) == status
        assert str(error) in capsys.readouterr().err
    afile = fake_checkpoint.parent / "afile"
    afile.write_text("x")
    for out in (afile, afile / "sub"):  # exit 1 (a DataError), and a NotADirectoryError traceback, before
        assert cli.main([str(fake_checkpoint), f"paint.out={out}", "paint.device=cpu"]) == 2
        assert f"paint.out={out}: {afile} is not a folder" in capsys.readouterr().err


def test_cli_paints_every_scene_with_a_cross_fitting_painter_and_checks_the_device(
        mixed_root, fake_checkpoint, tmp_path, monkeypatch, capsys):
    """A fold Painter's checkpoint stores data.held_out_fold: its paint covered only the scenes it had
    trained on ('3 written of 3'), none of the fold it never saw."""
    built = []

    def load_model(path, overrides=None):
        return FakeCascade(painter=GroundTruthStage()), OmegaConf.create(
            {"data": {"root": str(mixed_root), "held_out_fold": {"index": 0, "folds": 2}}})

    def build(cfg):
        built.append(cfg.data.held_out_fold)
        return datamodule(Path(cfg.data.root))

    monkeypatch.setattr("mtc.engine.checkpoint.load_model", load_model)
    monkeypatch.setattr("mtc.engine.build.build_datamodule", build)
    assert cli.main([str(fake_checkpoint), f"paint.out={tmp_path / 'cache'}", "paint.device=cpu"]) == 0
    assert built == [None]
    if not torch.cuda.is_available():
        assert cli.main([str(fake_checkpoint), f"paint.out={tmp_path / 'never'}", "paint.device=cuda"]) == 2
        assert "paint.device=cuda: CUDA is not available here" in capsys.readouterr().err
        assert not (tmp_path / "never").exists()


def test_cli_reports_unusable_checkpoints(tmp_path, capsys):
    missing = tmp_path / "missing.ckpt"
    assert cli.main([str(missing)]) == 2
    assert f"{missing}: checkpoint file does not exist" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_bytes(b"not a zip archive")
    assert cli.main([str(corrupt)]) == 2
    assert f"{corrupt}: cannot read the checkpoint safely" in capsys.readouterr().err
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}}, foreign)
    assert cli.main([str(foreign)]) == 2
    assert "no stored mtc configuration" in capsys.readouterr().err
    torch.save({"state_dict": {}, "mtc_config": None}, foreign)  # was OmegaConf's ConfigTypeError, naming no file
    assert cli.main([str(foreign)]) == 2
    assert f"{foreign}: its stored mtc configuration is a NoneType, not a mapping" in capsys.readouterr().err


def test_cli_parses_settings_and_overrides():
    checkpoint, settings = cli.parse_arguments(
        ["run/last.ckpt", "paint.out=/tmp/x", "paint.splits=[val,train]", "paint.head=aux", "paint.device=cuda:1",
         "paint.batch_size=4", "paint.overwrite=true", "data.root=/data", "data.eval_short_side=530"])
    assert checkpoint == Path("run/last.ckpt")
    assert settings.out == Path("/tmp/x") and settings.splits == ("val", "train") and settings.head == "aux"
    assert settings.device == "cuda:1" and settings.batch_size == 4 and settings.overwrite is True
    assert settings.overrides == ["data.root=/data", "data.eval_short_side=530"]
    checkpoint, settings = cli.parse_arguments(["checkpoint=a.ckpt", "paint.splits=train"])
    assert checkpoint == Path("a.ckpt") and settings.splits == ("train",) and settings.overwrite is False
    assert settings.head is None and settings.batch_size is None and settings.out is None


@pytest.mark.parametrize("argv, match", [
    ([], "give a checkpoint"),
    (["a.ckpt", "b.ckpt"], "two checkpoints"),
    (["a.ckpt", "paint.outdir=x"], "unknown setting 'paint.outdir'"),
    (["a.ckpt", "paint.splits=[test]"], "paint.splits"),
    (["a.ckpt", "paint.splits=[]"], "paint.splits"),
    (["a.ckpt", "paint.head=best"], "paint.head=best"),
    (["a.ckpt", "paint.overwrite=maybe"], "paint.overwrite"),
    (["a.ckpt", "paint.batch_size=0"], "paint.batch_size"),
    (["a.ckpt", "paint.batch_size=two"], "paint.batch_size"),
    (["a.ckpt", "paint.out="], "paint.out"),
    (["a.ckpt", "paint.splits=[train,"], r"paint.splits=\[train,: cannot parse the value"),
    (["a.ckpt", "paint.batch_size=2,4"], "paint.batch_size=2,4: one value, not a sweep"),
    # Accepted before, and changing nothing (mtc-eval refuses them too).
    (["a.ckpt", "trainer.max_epochs=1"], "trainer.max_epochs=1: mtc-paint paints in one process on paint.device"),
    (["a.ckpt", "seed=3"], "seed=3: mtc-paint trains nothing and draws no random number, so this changes nothing"),
    (["a.ckpt", "+eval.seeds=[1]"], r"\+eval.seeds=\[1\]: mtc-paint evaluates nothing"),
])
def test_cli_usage_errors_exit_2(argv, match, capsys):
    with pytest.raises(cli.UsageError, match=match):
        cli.parse_arguments(argv)
    assert cli.main(argv) == 2
    assert capsys.readouterr().err.startswith("mtc-paint: error: ")


def test_cli_help_and_default_folder_names(capsys, tmp_path):
    assert cli.main(["--help"]) == 0
    assert "paint.out=DIR" in capsys.readouterr().out
    checkpoint = tmp_path / "runs" / "2d run" / "checkpoints" / "epoch=3-step=10.ckpt"
    assert painting_engine.default_output_dir("/data", checkpoint) == Path("/data/mtc_painter/2d-run_epoch-3-step-10")
    assert painting_engine.default_output_dir("/data", tmp_path / "x" / "model.ckpt") == Path("/data/mtc_painter/x_model")
    # A painted cascade's own Painter runs are all called painter/ (or painter_folds/fold<k>/): the
    # cascade run's folder keeps two of them apart.
    for run in ("2026-12-22_06-39-49", "2026-12-22_07-41-02"):
        nested = tmp_path / "runs" / run / "painter" / "checkpoints" / "last.ckpt"
        assert painting_engine.default_output_dir("/data", nested) == Path(f"/data/mtc_painter/{run}_painter_last")
    fold = tmp_path / "runs" / "r1" / "painter_folds" / "fold2" / "checkpoints" / "last.ckpt"
    assert painting_engine.default_output_dir("/data", fold) == Path("/data/mtc_painter/r1_painter_folds_fold2_last")
    assert cli.override_argument("data.painter_cache_dir", "/plain/path") == "data.painter_cache_dir=/plain/path"


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=string.ascii_letters + string.digits + " /._-=',\\[]{}()$:\"~+@#!*?%&", min_size=1))
def test_suggested_override_parses_back_to_the_folder(folder):
    from hydra.core.override_parser.overrides_parser import OverridesParser

    words = shlex.split(cli.override_argument("data.painter_cache_dir", folder))
    assert len(words) == 1
    assert OverridesParser.create().parse_override(words[0]).value() == folder

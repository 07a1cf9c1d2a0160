"""Per-scene pictures of the 2D predictions: the inverse normalisation, panel layout and colours, the
per-panel mIoU (against mtc.evaluation.segmentation), output batches with the real stage keys, the
written PNGs, and one real SUN RGB-D batch."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mtc.data import batch as keys
from mtc.data.classes import NUM_SEG_CLASSES, SEG_IGNORE
from mtc.data.collate import collate_scenes
from mtc.data.dataset import SUNRGBDDataset
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.data.transforms import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, normalize_image
from mtc.evaluation.segmentation import evaluate_segmentation
from mtc.models.segmenter import segmentation_keys
from mtc.viz import SEG_PALETTE
from mtc.viz.draw import draw_legend, legend_slot
from mtc.viz import segmentation as viz
from mtc.viz.segmentation import (
    ERROR_COLOUR,
    batch_segmentation_pictures,
    denormalize_rgb,
    prediction_title,
    scene_miou,
    segmentation_panels,
    write_segmentation_pictures,
)

TITLE_BAR, GAP, LEGEND = 24, 4, 150
WHITE = np.array([255, 255, 255], dtype=np.uint8)


def panel_origin(index: int, panel_width: int) -> int:
    """x of panel ``index`` when every panel before it is ``panel_width`` wide (hstack_panels' layout)."""
    return index * (panel_width + GAP)


def pixel(picture: np.ndarray, panel: int, row: int, col: int, panel_width: int) -> np.ndarray:
    return picture[TITLE_BAR + row, panel_origin(panel, panel_width) + col]


# -- denormalize_rgb -------------------------------------------------------------------------
@settings(max_examples=30, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 12), st.integers(1, 12), st.just(3))),
       st.floats(0.0, 10.0))
def test_denormalize_inverts_normalize_image(rgb, depth_value):
    depth = np.full(rgb.shape[:2], depth_value, dtype=np.float32)
    image = normalize_image(rgb, depth)
    back = denormalize_rgb(image)
    assert back.dtype == np.uint8 and back.shape == rgb.shape
    assert np.abs(back.astype(int) - rgb.astype(int)).max() <= 1
    np.testing.assert_array_equal(denormalize_rgb(torch.from_numpy(image[:3])), back)  # torch, RGB only


def test_denormalize_is_exact_for_every_uint8_value():
    # Rounding (not truncating) makes the float32 round trip exact, not just within one step.
    values = np.arange(256, dtype=np.uint8)
    rgb = np.stack([np.tile(values, (3, 1)), np.tile(values[::-1], (3, 1)), np.roll(np.tile(values, (3, 1)), 7, 1)],
                   axis=-1)
    np.testing.assert_array_equal(denormalize_rgb(normalize_image(rgb, np.zeros(rgb.shape[:2], np.float32))), rgb)


def test_denormalize_clips_and_rejects_bad_images():
    mean = np.asarray(IMAGENET_MEAN_RGB)[:, None, None]
    std = np.asarray(IMAGENET_STD_RGB)[:, None, None]
    image = np.stack([(np.full((2, 2), v) - mean[c]) / std[c] for c, v in enumerate((-40.0, 300.0, 17.4))])
    np.testing.assert_array_equal(denormalize_rgb(image.astype(np.float32))[0, 0], [0, 255, 17])
    with pytest.raises(ValueError, match="shape"):
        denormalize_rgb(np.zeros((2, 5, 5), np.float32))
    with pytest.raises(ValueError, match="float"):
        denormalize_rgb(np.zeros((3, 5, 5), np.uint8))
    bad = np.zeros((4, 5, 5), np.float32)
    bad[1, 2, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        denormalize_rgb(bad)


# -- segmentation_panels ---------------------------------------------------------------------
def scene(height=20, width=30, pad=(12, 10)):
    """A padded scene: rgb (padding bright green), GT with classes 0, 1, 4 and an ignore pixel,
    and two predictions."""
    full = (height + pad[0], width + pad[1])
    rng = np.random.default_rng(0)
    rgb = np.zeros(full + (3,), np.uint8)
    rgb[:] = (0, 255, 0)
    rgb[:height, :width] = rng.integers(0, 200, (height, width, 3))
    gt = np.full(full, SEG_IGNORE, np.int64)
    gt[:height, :width] = 0
    gt[2:8, 3:10] = 1
    gt[10:15, 12:20] = 4
    gt[0, 0] = SEG_IGNORE
    first = gt.copy()
    first[first == SEG_IGNORE] = 0
    second = np.full(full, 7, np.int64)
    return rgb, gt, {"painter DL3": first, "painter Aux": second}


def test_panels_have_the_layout_and_colours_and_crop_the_padding():
    rgb, gt, predictions = scene()
    picture = segmentation_panels(rgb, gt, predictions, valid_hw=(20, 30))
    # RGB, GT, two predictions at 30 px, the legend, 4 px gaps; one title bar. 20 px hold one legend
    # row: its 5 entries (labels 0, 1, 4, 7 and ignore) take 5 columns.
    assert picture.shape == (TITLE_BAR + 20, 4 * 30 + 5 * LEGEND + 4 * GAP, 3)
    np.testing.assert_array_equal(picture[TITLE_BAR:, :30], rgb[:20, :30])
    assert not (picture[TITLE_BAR:, :4 * 30 + 3 * GAP] == (0, 255, 0)).all(-1).any()  # padding cropped away
    for row, col, label in ((1, 1, 0), (4, 5, 1), (12, 15, 4)):
        np.testing.assert_array_equal(pixel(picture, 1, row, col, 30), SEG_PALETTE[label])
        np.testing.assert_array_equal(pixel(picture, 2, row, col, 30), SEG_PALETTE[label])
        np.testing.assert_array_equal(pixel(picture, 3, row, col, 30), SEG_PALETTE[7])
    np.testing.assert_array_equal(pixel(picture, 1, 0, 0, 30), WHITE)  # GT ignore: white
    np.testing.assert_array_equal(pixel(picture, 2, 0, 0, 30), SEG_PALETTE[0])  # predicted background: black
    # No crop: the padded size, padding is GT ignore.
    uncropped = segmentation_panels(rgb, gt, predictions)
    assert uncropped.shape == (TITLE_BAR + 32, 4 * 40 + 5 * LEGEND + 4 * GAP, 3)
    np.testing.assert_array_equal(pixel(uncropped, 1, 25, 35, 40), WHITE)


def legend_swatch(picture: np.ndarray, entry: int, legend_x: int) -> np.ndarray:
    """Centre of legend entry ``entry``'s colour swatch (draw_legend: x + 6..20, y - 10..y + 2)."""
    x, y = legend_slot(entry, picture.shape[0] - TITLE_BAR, LEGEND)
    return picture[TITLE_BAR + y - 4, legend_x + x + 13]


@pytest.mark.parametrize("height", [64, 96, 120, 240])
def test_a_short_legend_wraps_into_columns_and_drops_no_label(height):
    """It stopped at the bottom: at 120 px, the main job's evaluation size, 5 of 11 labels and the
    ignore row were missing from figures that drew them."""
    legend = draw_legend(height)
    rows = (height - 18) // 20 + 1
    assert legend.shape == (height, 150 * -(-(NUM_SEG_CLASSES + 1) // rows), 3)
    for entry in range(NUM_SEG_CLASSES):
        x, y = legend_slot(entry, height, 150)
        np.testing.assert_array_equal(legend[y - 4, x + 13], SEG_PALETTE[entry])
    x, y = legend_slot(NUM_SEG_CLASSES, height, 150)
    assert (legend[y - 10, x + 6:x + 21] == 0).all() and (legend[y - 4, x + 13] == 255).all()  # ignore: outlined


def test_legend_lists_the_labels_present_and_the_ignore_colour():
    rgb, gt, predictions = scene(height=200)
    picture = segmentation_panels(rgb, gt, predictions, valid_hw=(200, 30), ignore_colour=(90, 60, 30))
    legend_x = panel_origin(4, 30)
    present = [0, 1, 4, 7]  # GT's 0, 1, 4 and the second prediction's 7
    for entry, label in enumerate(present):
        np.testing.assert_array_equal(legend_swatch(picture, entry, legend_x), SEG_PALETTE[label])
    np.testing.assert_array_equal(legend_swatch(picture, len(present), legend_x), (90, 60, 30))
    np.testing.assert_array_equal(pixel(picture, 1, 0, 0, 30), (90, 60, 30))  # and in the GT panel
    assert (legend_swatch(picture, len(present) + 1, legend_x) == 255).all()  # nothing after "ignore"


def test_show_errors_marks_wrong_labelled_pixels_only():
    rgb, gt, predictions = scene()
    predictions = {"p": predictions["painter DL3"].copy()}
    predictions["p"][4, 5] = 2      # wrong on a class-1 pixel
    predictions["p"][0, 0] = 3      # "wrong" on the ignore pixel: not an error
    picture = segmentation_panels(rgb, gt, predictions, valid_hw=(20, 30), show_errors=True)
    np.testing.assert_array_equal(pixel(picture, 2, 4, 5, 30), ERROR_COLOUR)
    np.testing.assert_array_equal(pixel(picture, 2, 0, 0, 30), SEG_PALETTE[3])
    np.testing.assert_array_equal(pixel(picture, 2, 12, 15, 30), SEG_PALETTE[4])
    assert (pixel(picture, 1, 4, 5, 30) == SEG_PALETTE[1]).all()  # the GT panel is unchanged


def test_panels_reject_bad_inputs_naming_the_field():
    rgb, gt, predictions = scene()
    with pytest.raises(ValueError, match="rgb"):
        segmentation_panels(rgb.astype(np.float32), gt, predictions)
    bad_gt = gt.copy()
    bad_gt[3, 3] = 12
    with pytest.raises(ValueError, match="gt has labels outside"):
        segmentation_panels(rgb, bad_gt, predictions)
    with pytest.raises(ValueError, match="prediction 'painter Aux'"):
        segmentation_panels(rgb, gt, {"painter Aux": np.full(gt.shape, SEG_IGNORE)})
    with pytest.raises(ValueError, match="prediction 'x' must be an \\(32, 40\\)"):
        segmentation_panels(rgb, gt, {"x": np.zeros((5, 5), np.int64)})
    with pytest.raises(ValueError, match="float"):
        segmentation_panels(rgb, gt, {"x": gt.astype(np.float32)})
    with pytest.raises(ValueError, match="valid_hw"):
        segmentation_panels(rgb, gt, predictions, valid_hw=(33, 40))
    with pytest.raises(ValueError, match="ignore_colour"):
        segmentation_panels(rgb, gt, predictions, ignore_colour=(255, 255))


# -- the per-panel mIoU ----------------------------------------------------------------------
def test_scene_miou_matches_a_hand_computed_case_and_the_evaluation_module():
    # GT: 6 background, 5 of class 1, 1 ignore. Prediction: class 1 on 2 background pixels and on
    # 4 of the 5 class-1 pixels, class 3 on the other class-1 pixel and on the ignore pixel.
    gt = np.array([[0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, SEG_IGNORE]])
    pred = np.array([[0, 0, 0, 0, 1, 1], [1, 1, 1, 1, 3, 3]])
    # background: TP 4, FP 0, FN 2 -> 4/6; class 1: TP 4, FP 2, FN 1 -> 4/7; class 3: TP 0 FP 1 -> 0.
    expected = (4 / 6 + 4 / 7 + 0.0) / 3
    assert scene_miou(pred, gt) == pytest.approx(expected, abs=1e-12)
    assert scene_miou(pred, gt) == pytest.approx(evaluate_segmentation([pred], [gt]).miou, abs=1e-15)
    assert np.isnan(scene_miou(pred, np.full_like(gt, SEG_IGNORE)))


def test_panel_titles_carry_the_scene_miou(monkeypatch):
    rgb, gt, predictions = scene()
    seen = []

    def record(name, miou):
        seen.append((name, miou))
        return prediction_title(name, miou)

    monkeypatch.setattr(viz, "prediction_title", record)
    segmentation_panels(rgb, gt, predictions, valid_hw=(20, 30))
    assert [name for name, _ in seen] == ["painter DL3", "painter Aux"]
    for (name, miou), labels in zip(seen, predictions.values()):
        assert miou == evaluate_segmentation([labels[:20, :30]], [gt[:20, :30]]).miou
    assert seen[0][1] == 1.0 and 0.0 == seen[1][1]  # exact GT; all 7 where 7 never occurs in GT
    seen.clear()
    segmentation_panels(rgb, gt, predictions, show_miou=False)
    assert [miou for _, miou in seen] == [None, None]


def test_prediction_title_format():
    assert prediction_title("painter DL3", 0.4567) == "painter DL3 (mIoU 45.7%)"
    assert prediction_title("painter DL3", float("nan")) == "painter DL3 (mIoU n/a)"
    assert prediction_title("painter DL3", None) == "painter DL3"


# -- output batches --------------------------------------------------------------------------
def fake_output_batch(sizes=((20, 30), (32, 25), (11, 40)), stages=("painter", "seg3dto2d"), seed=0) -> dict:
    """A padded data batch (image, seg_gt, image_size, scene_id) with random logits of ``stages``."""
    generator = torch.Generator().manual_seed(seed)
    count, height, width = len(sizes), 32, 40
    image = torch.zeros(count, 4, height, width)
    seg_gt = torch.full((count, height, width), SEG_IGNORE, dtype=torch.int64)
    for index, (h, w) in enumerate(sizes):
        image[index, :, :h, :w] = torch.randn(4, h, w, generator=generator)
        seg_gt[index, :h, :w] = torch.randint(0, NUM_SEG_CLASSES, (h, w), generator=generator)
    batch = {keys.IMAGE: image, keys.SEG_GT: seg_gt, keys.IMAGE_SIZE: torch.tensor(sizes),
             keys.IMAGE_VALID: seg_gt != SEG_IGNORE, keys.SCENE_ID: [f"{index + 1:06d}" for index in range(count)]}
    for stage in stages:
        stage_keys = segmentation_keys(stage)
        for key in (stage_keys.dl3_logits, stage_keys.aux_logits):
            batch[key] = torch.randn(count, NUM_SEG_CLASSES, height, width, generator=generator) * 3
    return batch


def test_batch_pictures_one_per_scene_with_each_stage_and_head(single_torch_thread):
    batch = fake_output_batch()
    pictures = batch_segmentation_pictures(batch, ["painter", "seg3dto2d"])
    assert [scene_id for scene_id, _ in pictures] == ["000001", "000002", "000003"]
    for (scene_id, picture), (h, w) in zip(pictures, batch[keys.IMAGE_SIZE].tolist()):
        # RGB, GT, 2 stages x 3 heads, legend: 8 panels of width w, 9 gaps; the legend's columns hold
        # every label present (all 11, random GT) and ignore.
        columns = legend_slot(NUM_SEG_CLASSES, h, 1)[0] + 1
        assert picture.shape == (TITLE_BAR + h, 8 * w + columns * LEGEND + 8 * GAP, 3)
    # Scene 2's "seg3dto2d DL3+Aux" panel (index 7) is the argmax of the mean of the two softmaxes.
    index, (h, w) = 1, batch[keys.IMAGE_SIZE][1].tolist()
    stage_keys = segmentation_keys("seg3dto2d")
    dl3, aux = batch[stage_keys.dl3_logits][index], batch[stage_keys.aux_logits][index]
    expected = (torch.exp(dl3) / torch.exp(dl3).sum(0) + torch.exp(aux) / torch.exp(aux).sum(0)).argmax(0)
    panel = pictures[index][1][TITLE_BAR:, panel_origin(7, w):panel_origin(7, w) + w]
    np.testing.assert_array_equal(panel, SEG_PALETTE[expected[:h, :w].numpy()])
    # ... and the "painter Aux" panel (index 3) the argmax of the aux logits.
    aux = batch[segmentation_keys("painter").aux_logits][index]
    panel = pictures[index][1][TITLE_BAR:, panel_origin(3, w):panel_origin(3, w) + w]
    np.testing.assert_array_equal(panel, SEG_PALETTE[aux.argmax(0)[:h, :w].numpy()])
    assert len(batch_segmentation_pictures(batch, ["painter"], heads=["dl3"], max_scenes=2)) == 2


def test_batch_pictures_name_what_is_missing():
    batch = fake_output_batch(stages=("painter",))
    with pytest.raises(ValueError, match=r"'seg3dto2d_dl3_logits'.*keys present: .*'painter_aux_logits'"):
        batch_segmentation_pictures(batch, ["painter", "seg3dto2d"])
    with pytest.raises(ValueError, match="unknown segmentation head"):
        batch_segmentation_pictures(batch, ["painter"], heads=["dl3", "fcn"])
    batch["painter_aux_logits"] = batch["painter_aux_logits"][..., :20]
    with pytest.raises(ValueError, match="painter_aux_logits.*seg_gt"):
        batch_segmentation_pictures(batch, ["painter"])


def test_write_pictures_stops_at_max_scenes(tmp_path: Path, single_torch_thread):
    pulled = []

    def batches():
        for seed in range(3):
            pulled.append(seed)
            batch = fake_output_batch(seed=seed)
            batch[keys.SCENE_ID] = [f"{seed}{index:05d}" for index in range(3)]
            yield batch

    paths = write_segmentation_pictures(batches(), ["painter"], tmp_path / "pictures", max_scenes=4, heads=["dl3"])
    assert [path.name for path in paths] == ["000000_seg.png", "000001_seg.png", "000002_seg.png", "100000_seg.png"]
    assert pulled == [0, 1]
    assert sorted(p.name for p in (tmp_path / "pictures").iterdir()) == sorted(p.name for p in paths)  # no temp files
    expected = batch_segmentation_pictures(fake_output_batch(seed=1), ["painter"], heads=["dl3"], max_scenes=1)[0][1]
    np.testing.assert_array_equal(cv2.imread(str(paths[3]))[:, :, ::-1], expected)
    assert write_segmentation_pictures(batches(), ["painter"], tmp_path, max_scenes=0) == []
    bad = fake_output_batch()
    bad[keys.SCENE_ID][0] = "../x"
    with pytest.raises(ValueError, match="scene id"):
        write_segmentation_pictures([bad], ["painter"], tmp_path)


# -- real data -------------------------------------------------------------------------------
def test_real_scenes_with_gt_derived_logits(sunrgbd_mini: Path, tmp_path: Path, single_torch_thread):
    reader = SUNRGBDReader(sunrgbd_mini, cache_dir=tmp_path / "points")
    scene_ids = ["000001", "000002"]
    for scene_id in scene_ids:
        reader.cache_points(scene_id)
    dataset = SUNRGBDDataset(sunrgbd_mini, scene_ids=scene_ids, num_points=2000, point_cache_dir=tmp_path / "points")
    batch = collate_scenes([dataset[0], dataset[1]])
    seg_gt = batch[keys.SEG_GT]
    # DL3: the GT itself (ignore -> background); Aux: the same with every "bed" pixel called "table".
    target = torch.where(seg_gt == SEG_IGNORE, 0, seg_gt)
    dl3 = torch.nn.functional.one_hot(target, NUM_SEG_CLASSES).permute(0, 3, 1, 2).float() * 10
    aux = torch.nn.functional.one_hot(torch.where(target == 1, 2, target), NUM_SEG_CLASSES).permute(0, 3, 1, 2)
    batch.update({"painter_dl3_logits": dl3, "painter_aux_logits": aux.float() * 10})
    seen = []
    original = viz.prediction_title
    viz.prediction_title = lambda name, miou: seen.append((name, miou)) or original(name, miou)
    try:
        pictures = batch_segmentation_pictures(batch, ["painter"], heads=["dl3", "aux"])
    finally:
        viz.prediction_title = original
    assert [scene_id for scene_id, _ in pictures] == scene_ids
    for index, (_, picture) in enumerate(pictures):
        h, w = batch[keys.IMAGE_SIZE][index].tolist()
        assert picture.shape == (TITLE_BAR + h, 4 * w + LEGEND + 4 * GAP, 3)
        gt_panel = picture[TITLE_BAR:, panel_origin(1, w):panel_origin(1, w) + w]
        gt = seg_gt[index, :h, :w].numpy()
        np.testing.assert_array_equal(gt_panel[gt != SEG_IGNORE], SEG_PALETTE[gt[gt != SEG_IGNORE]])
        assert (gt_panel[gt == SEG_IGNORE] == 255).all()
        rgb_panel = picture[TITLE_BAR:, :w]
        assert np.abs(rgb_panel.astype(int) - dataset[index]["image_rgb"].numpy().astype(int)).max() <= 1
    dl3_mious = [miou for name, miou in seen if name == "painter DL3"]
    aux_mious = [miou for name, miou in seen if name == "painter Aux"]
    assert dl3_mious == [1.0, 1.0]
    for index, miou in enumerate(aux_mious):
        h, w = batch[keys.IMAGE_SIZE][index].tolist()
        gt = seg_gt[index, :h, :w]
        pred = torch.where(target[index, :h, :w] == 1, 2, target[index, :h, :w])
        assert miou == evaluate_segmentation([pred], [gt]).miou
        assert (miou < 1.0) == bool((gt == 1).any())


def test_long_titles_fit_small_panels_on_two_lines():
    from mtc.viz.draw import hstack_panels

    panel = np.zeros((10, 120, 3), np.uint8)
    picture = hstack_panels([panel, panel], ["seg3dto2d DL3+Aux (mIoU 24.4%)", "RGB"])
    inked = (picture[:TITLE_BAR, :120] < 128).any(-1)
    assert inked.any() and not inked[:, 120 - 5:].any()  # the text stays inside its panel
    assert inked[:12].any() and inked[13:].any()  # split before " (" onto two lines
    short = (picture[:TITLE_BAR, 124:] < 128).any(-1)
    rows = np.flatnonzero(short.any(1))
    assert rows.max() - rows.min() < 14  # a title that fits stays on one line

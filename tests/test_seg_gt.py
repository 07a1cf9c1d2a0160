import numpy as np

from mtc.data.classes import CLASS_TO_INDEX, SEG_IGNORE
from mtc.data.seg_gt import point_seg_labels, rasterize_depth, rasterize_labels, seg_gt_from_boxes
from mtc.data.sunrgbd import SUNRGBDReader


def test_point_rule_one_none_several_boxes():
    boxes = np.array([[0, 0, 0, 2, 2, 2, 0], [1.5, 0, 0, 2, 2, 2, 0]], dtype=np.float32)
    labels = np.array([CLASS_TO_INDEX["chair"], CLASS_TO_INDEX["table"]])
    points = np.array([[-0.5, 0, 0], [2.2, 0, 0], [0.8, 0, 0], [5, 5, 5]], dtype=np.float32)
    out = point_seg_labels(points, boxes, labels)
    assert out.tolist() == [CLASS_TO_INDEX["chair"] + 1, CLASS_TO_INDEX["table"] + 1, SEG_IGNORE, 0]


def test_pixel_rule_agreement_conflict_and_no_depth():
    pixels = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [2, 0], [2, 0]])
    labels = np.array([4, 4, 4, 0, 3, 7], dtype=np.uint8)
    mask = rasterize_labels(pixels, labels, 2, 3)
    assert mask[0].tolist() == [4, SEG_IGNORE, SEG_IGNORE]   # agree; class vs background; two classes
    assert (mask[1] == SEG_IGNORE).all()                      # no depth point at all


def test_depth_image_keeps_nearest_point():
    pixels = np.array([[1, 1], [1, 1], [0, 0]])
    depth = rasterize_depth(pixels, np.array([3.0, 2.0, 5.0]), 2, 2)
    assert depth.tolist() == [[5.0, 0.0], [0.0, 2.0]]


def test_real_scene_mask_is_consistent_with_points(sunrgbd_mini):
    scene = SUNRGBDReader(sunrgbd_mini).read_scene("2")
    mask = seg_gt_from_boxes(scene.points, scene.pixels, scene.boxes, scene.labels, scene.height, scene.width)
    assert mask.shape == (530, 730)
    has_point = np.zeros(mask.shape, bool)
    has_point[scene.pixels[:, 1], scene.pixels[:, 0]] = True
    assert (mask[~has_point] == SEG_IGNORE).all()
    bed = CLASS_TO_INDEX["bed"] + 1
    assert (mask == bed).sum() > 50_000 and (mask == 0).sum() > 50_000
    values = set(np.unique(mask).tolist())
    assert values <= {0, bed, CLASS_TO_INDEX["night_stand"] + 1, SEG_IGNORE}

"""draw_boxes_3d: boxes land where their corners project, however far off the image or
around the camera they reach; bad boxes are refused by index."""

from __future__ import annotations

import numpy as np
import pytest

from mtc.geometry import box_corners, depth_to_camera
from mtc.viz.draw import class_colour, draw_boxes_3d

H, W = 120, 160
RTILT = np.eye(3)
K = np.array([[100.0, 0.0, 81.0], [0.0, 100.0, 61.0], [0.0, 0.0, 1.0]])   # MATLAB 1-based centre (80, 60)


def drawn(boxes, labels=None) -> np.ndarray:
    image = np.zeros((H, W, 3), np.uint8)
    labels = np.zeros(len(boxes), np.int64) if labels is None else labels
    return draw_boxes_3d(image, np.asarray(boxes, np.float64), labels, RTILT, K).any(-1)


def test_a_box_is_drawn_inside_the_rectangle_of_its_projected_corners():
    box = np.array([[0.2, 3.0, -0.1, 1.0, 0.8, 0.6, 0.4]])
    camera = depth_to_camera(box_corners(box).reshape(-1, 3), RTILT)
    uv = (camera @ K.T)[:, :2] / camera[:, 2:3] - 1.0
    rows, cols = np.nonzero(drawn(box))
    assert len(rows) > 100
    reach = 4  # a 2-pixel antialiased line lights pixels 2.5 px beside its centre, a little more at the caps
    assert cols.min() >= uv[:, 0].min() - reach and cols.max() <= uv[:, 0].max() + reach
    assert rows.min() >= uv[:, 1].min() - reach and rows.max() <= uv[:, 1].max() + reach
    image = draw_boxes_3d(np.zeros((H, W, 3), np.uint8), box, np.array([3]), RTILT, K)
    corner = np.rint(uv[0]).astype(int)
    assert (image[corner[1], corner[0]] == class_colour(3)).all()


def test_boxes_far_off_the_image_or_around_the_camera_draw_without_overflow():
    """Coordinates of 1e6 m boxes overflowed cv2.line's fixed-point ints ("Can't parse 'pt1'")."""
    around_the_camera = [0.0, 0.0, 0.0, 1e6, 1e6, 1e6, 0.3]
    drawn([around_the_camera])   # the check is that it draws without an error: its edges may or may not cross the view
    far_aside = [1e5, 3.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    assert not drawn([far_aside]).any()
    long_across = [0.0, 5.0, 0.0, 1e6, 0.5, 0.5, 0.0]   # spans the view from far left to far right
    lit = drawn([long_across])
    assert lit[:, 0].any() and lit[:, -1].any()        # its edges cross the whole image
    behind = [0.0, -3.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    assert not drawn([behind]).any()


def test_bad_boxes_are_refused_by_index():
    good = [0.0, 3.0, 0.0, 1.0, 1.0, 1.0, 0.0]
    with pytest.raises(ValueError, match="box 1 is not finite"):
        drawn([good, [np.nan, 3.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match=r"must be \(M, 7\) with M labels, got \(2, 7\) and 1 labels"):
        drawn([good, good], labels=np.zeros(1, np.int64))

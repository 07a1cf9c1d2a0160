"""Exact rotated 3D IoU: analytic cases, degenerate pairs, shapely as an independent reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Polygon

from mtc.geometry import (axis_aligned_iou, axis_aligned_iou_aligned, bev_intersection_area, box3d_iou,
                          box3d_iou_aligned, box_corners, boxes_to_axis_aligned, rotate_boxes_z)
from mtc.geometry.iou import box3d_iou_upper_bound


def shapely_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Independent reference: shapely polygon intersection x z overlap."""
    bev_a, bev_b = Polygon(box_corners(a)[:4, :2]), Polygon(box_corners(b)[:4, :2])
    area = bev_a.intersection(bev_b).area
    overlap_z = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    intersection = area * overlap_z
    union = np.prod(a[3:6]) + np.prod(b[3:6]) - intersection
    return intersection / union if union > 0 else 0.0


def random_boxes(rng: np.random.Generator, n: int, spread: float = 1.0) -> np.ndarray:
    return np.concatenate([rng.uniform(-spread, spread, (n, 3)), rng.uniform(0.05, 2.0, (n, 3)),
                           rng.uniform(-2 * np.pi, 2 * np.pi, (n, 1))], 1)


box_values = st.tuples(
    st.floats(-2, 2), st.floats(-2, 2), st.floats(-1, 1),
    st.floats(0.05, 3), st.floats(0.05, 3), st.floats(0.05, 3), st.floats(-7, 7))


# -- analytic cases ---------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 4, math.pi / 2, 2.5, -math.pi])
def test_identical_boxes_have_iou_one(dtype, yaw):
    box = torch.tensor([[1.5, -2.0, 0.7, 1.2, 0.6, 0.9, yaw]], dtype=dtype)
    tolerance = 1e-12 if dtype == torch.float64 else 1e-5
    assert box3d_iou(box, box).item() == pytest.approx(1.0, abs=tolerance)
    assert box3d_iou(box, box).dtype == dtype


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0])
def test_shifted_by_half_gives_one_third(yaw):
    # Two unit cubes overlapping over half their length along their heading: 0.5 / 1.5.
    a = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, yaw])
    b = a.copy()
    b[0], b[1] = 0.5 * math.cos(yaw), 0.5 * math.sin(yaw)
    assert box3d_iou_aligned(a, b) == pytest.approx(1 / 3, abs=1e-12)
    # The same in z: 0.5 / 1.5 too.
    c = a.copy()
    c[2] = 0.5
    assert box3d_iou_aligned(a, c) == pytest.approx(1 / 3, abs=1e-12)


def test_one_box_inside_the_other():
    outer = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.4])
    inner = np.array([0.3, 0.1, 0.2, 1.0, 0.5, 0.5, 1.1])
    expected = (1.0 * 0.5 * 0.5) / (4 * 2 * 2)
    assert box3d_iou_aligned(outer, inner) == pytest.approx(expected, abs=1e-12)
    assert box3d_iou_aligned(inner, outer) == pytest.approx(expected, abs=1e-12)


def test_quarter_turn_with_swapped_sizes_is_the_same_box():
    a = np.array([[0.2, 0.4, 0.0, 2.0, 1.0, 1.0, 0.3]])
    b = np.array([[0.2, 0.4, 0.0, 1.0, 2.0, 1.0, 0.3 + math.pi / 2]])
    assert box3d_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    b_half_turn = np.array([[0.2, 0.4, 0.0, 2.0, 1.0, 1.0, 0.3 + math.pi]])
    assert box3d_iou(a, b_half_turn)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_square_and_its_45_degree_turn_overlap_in_a_regular_octagon():
    # The overlap of a unit square and the same square turned 45 deg is an octagon of area 2(sqrt2 - 1).
    a = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    b = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, math.pi / 4])
    octagon = 2 * (math.sqrt(2) - 1)
    assert bev_intersection_area(a[None], b[None])[0, 0] == pytest.approx(octagon, abs=1e-12)
    assert box3d_iou_aligned(a, b) == pytest.approx(octagon / (2 - octagon), abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.9])
def test_touching_and_disjoint_boxes_give_zero(yaw):
    a = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, yaw])
    touching = a.copy()
    touching[0], touching[1] = math.cos(yaw), math.sin(yaw)   # face to face along the heading
    above = a.copy()
    above[2] = 1.0                                            # resting on top
    far = a.copy()
    far[0] = 10.0
    for other in (touching, above, far):
        assert box3d_iou_aligned(a, other) == pytest.approx(0.0, abs=1e-12)


def test_shared_edge_overlap_is_counted_once():
    # b shares a's bottom and top faces' edges exactly (same y extent), overlapping half in x.
    a = np.array([0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0])
    b = np.array([1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0])
    assert box3d_iou_aligned(a, b) == pytest.approx(1 / 3, abs=1e-12)
    # Same pair, turned and moved together (edges shared but no longer axis-aligned).
    for angle in (0.3, 1.0, math.pi / 3):
        ra, rb = rotate_boxes_z(a, angle), rotate_boxes_z(b, angle)
        ra[:2] += 3.0
        rb[:2] += 3.0
        assert box3d_iou_aligned(ra, rb) == pytest.approx(1 / 3, abs=1e-10)


def test_corner_touching_boxes():
    a = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    b = np.array([1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0])     # share only the corner (0.5, 0.5)
    assert box3d_iou_aligned(a, b) == pytest.approx(0.0, abs=1e-12)
    c = np.array([0.5, 0.5, 0.0, 1.0, 1.0, 1.0, math.pi / 4])  # a diamond with a vertex on a's corner
    assert box3d_iou_aligned(a, c) == pytest.approx(shapely_iou(a, c), abs=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_zero_size_boxes_give_zero_not_nan(dtype):
    boxes = torch.tensor([
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0],   # flat in x
        [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.3],   # flat in z
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],   # a point
        [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0],   # a normal box around them
    ], dtype=dtype)
    iou = box3d_iou(boxes, boxes)
    assert torch.isfinite(iou).all()
    assert torch.equal(iou[:3], torch.zeros_like(iou[:3]))
    assert torch.equal(iou[:, :3], torch.zeros_like(iou[:, :3]))
    assert iou[3, 3].item() == pytest.approx(1.0, abs=1e-5)


# -- independent reference and properties ------------------------------------------------------

def test_matches_shapely_on_random_pairs():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 400), random_boxes(rng, 400)
    expected = np.array([shapely_iou(x, y) for x, y in zip(a, b)])
    assert (expected > 0).mean() > 0.3  # the test set has many genuine overlaps
    np.testing.assert_allclose(box3d_iou_aligned(a, b), expected, atol=1e-12)
    np.testing.assert_allclose(box3d_iou_aligned(a.astype(np.float32), b.astype(np.float32)), expected, atol=2e-5)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(box_values, box_values)
def test_matches_shapely_property(a, b):
    a, b = np.array(a), np.array(b)
    assert box3d_iou_aligned(a, b) == pytest.approx(shapely_iou(a, b), abs=1e-10)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(box_values, st.integers(0, 3), st.sampled_from([0.0, 1e-9, 1e-6, 0.5]),
       st.sampled_from([0.0, 1e-12, 1e-7, 0.1]), st.booleans())
def test_near_degenerate_pairs_match_shapely(a, quarter_turns, shift, yaw_noise, swap_sizes):
    # b is a turned by multiples of 90 deg (sizes swapped to match, or not), shifted along a's
    # heading by 0 / a hair / a lot: collinear and nearly collinear edges, shared corners.
    a = np.array(a)
    b = a.copy()
    b[6] += quarter_turns * math.pi / 2 + yaw_noise
    if swap_sizes and quarter_turns % 2:
        b[3], b[4] = a[4], a[3]
    b[0] += shift * math.cos(a[6]) * a[3]
    b[1] += shift * math.sin(a[6]) * a[3]
    assert box3d_iou_aligned(a, b) == pytest.approx(shapely_iou(a, b), abs=1e-9)


@settings(max_examples=80, deadline=None, derandomize=True)
@given(box_values, box_values, st.floats(-7, 7), st.floats(-5, 5), st.floats(-5, 5))
def test_symmetric_and_invariant_to_moving_both(a, b, angle, dx, dy):
    a, b = np.array([a]), np.array([b])
    iou = box3d_iou(a, b)[0, 0]
    assert 0.0 <= iou <= 1.0
    assert box3d_iou(b, a)[0, 0] == pytest.approx(iou, abs=1e-10)
    moved_a, moved_b = rotate_boxes_z(a, angle), rotate_boxes_z(b, angle)
    moved_a[:, :2] += (dx, dy)
    moved_b[:, :2] += (dx, dy)
    assert box3d_iou(moved_a, moved_b)[0, 0] == pytest.approx(iou, abs=1e-9)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(box_values, box_values)
def test_upper_bound_is_an_upper_bound(a, b):
    a, b = np.array(a), np.array(b)
    assert box3d_iou_upper_bound(a, b) >= box3d_iou_aligned(a, b) - 1e-12


def test_pairwise_aligned_chunking_and_broadcasting_agree():
    rng = np.random.default_rng(1)
    a, b = torch.from_numpy(random_boxes(rng, 23)), torch.from_numpy(random_boxes(rng, 17))
    full = box3d_iou(a, b)
    assert full.shape == (23, 17)
    # Results may differ in the last bit only (the order of vectorised sums changes with the chunk).
    torch.testing.assert_close(box3d_iou(a, b, chunk_pairs=7), full, rtol=0, atol=1e-14)
    aligned = box3d_iou_aligned(a[:, None, :], b[None, :, :], chunk_pairs=5)
    torch.testing.assert_close(aligned, full, rtol=0, atol=1e-14)
    batch_a, batch_b = a[:20].reshape(4, 5, 7), b[:12].reshape(4, 3, 7)
    batched = box3d_iou(batch_a, batch_b)
    assert batched.shape == (4, 5, 3)
    for i in range(4):
        torch.testing.assert_close(batched[i], box3d_iou(batch_a[i], batch_b[i]), rtol=0, atol=1e-14)
    # Leading dimensions broadcast: one set of boxes against a batch.
    torch.testing.assert_close(box3d_iou(a[:5], batch_b), torch.stack([box3d_iou(a[:5], x) for x in batch_b]))
    assert box3d_iou(a[:0], b).shape == (0, 17)
    assert box3d_iou_aligned(a[:0], b[:0]).shape == (0,)


def test_dtype_follows_input_or_request():
    rng = np.random.default_rng(2)
    a32 = torch.from_numpy(random_boxes(rng, 6)).float()
    assert box3d_iou(a32, a32).dtype == torch.float32
    assert box3d_iou(a32, a32, dtype=torch.float64).dtype == torch.float64
    assert box3d_iou(a32.half(), a32.half()).dtype == torch.float32
    out = box3d_iou_aligned(a32.numpy(), a32.numpy(), dtype=np.float64)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    with pytest.raises(ValueError, match="float32 or float64"):
        box3d_iou(a32, a32, dtype=torch.int64)


def test_bev_area_matches_shapely():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 50), random_boxes(rng, 60)
    area = bev_intersection_area(a, b)
    expected = np.array([[Polygon(box_corners(x)[:4, :2]).intersection(Polygon(box_corners(y)[:4, :2])).area
                          for y in b] for x in a])
    np.testing.assert_allclose(area, expected, atol=1e-12)


def test_bad_input_is_a_clear_error():
    good = np.zeros((2, 7))
    good[:, 3:6] = 1
    with pytest.raises(ValueError, match="boxes_a must have shape"):
        box3d_iou(np.zeros((2, 6)), good)
    nan = good.copy()
    nan[1, 0] = np.nan
    with pytest.raises(ValueError, match="boxes_b contains NaN"):
        box3d_iou(good, nan)
    negative = good.copy()
    negative[0, 4] = -1
    with pytest.raises(ValueError, match="boxes_a has negative sizes"):
        box3d_iou_aligned(negative, good)
    with pytest.raises(ValueError, match="chunk_pairs"):
        box3d_iou(good, good, chunk_pairs=0)


# -- axis-aligned IoU --------------------------------------------------------------------------

def test_axis_aligned_iou_analytic_and_against_corners():
    a = np.array([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0]])
    b = np.array([[1.0, 0.0, 0.0, 3.0, 1.0, 1.0], [5.0, 5.0, 5.0, 6.0, 6.0, 6.0],
                  [0.5, 0.25, 0.25, 1.5, 0.75, 0.75]])
    np.testing.assert_allclose(axis_aligned_iou(a, b)[0], [1 / 3, 0.0, 0.25 / 2], atol=1e-15)
    np.testing.assert_allclose(axis_aligned_iou_aligned(a[0], b[2]), 0.125, atol=1e-15)
    # For unrotated boxes the axis-aligned IoU of the extents is the rotated IoU.
    rng = np.random.default_rng(4)
    boxes = random_boxes(rng, 30)
    boxes[:, 6] = 0
    extents = boxes_to_axis_aligned(boxes)
    np.testing.assert_allclose(axis_aligned_iou(extents, extents), box3d_iou(boxes, boxes), atol=1e-12)


def test_axis_aligned_degenerate_and_bad_input():
    point = np.array([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    assert axis_aligned_iou(point, point)[0, 0] == 0.0  # empty union: 0, not NaN
    with pytest.raises(ValueError, match="max < min"):
        axis_aligned_iou(np.array([[1.0, 0, 0, 0, 1, 1]]), point)
    with pytest.raises(ValueError, match="shape"):
        axis_aligned_iou(np.zeros((2, 7)), point)

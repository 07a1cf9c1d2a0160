import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.geometry import (
    box_corners,
    boxes_holding_points,
    first_containing_box,
    first_points_in_boxes,
    boxes_to_axis_aligned,
    enlarge_boxes,
    flip_boxes_x,
    from_box_frame,
    geometric_features,
    points_in_boxes,
    rotate_boxes_z,
    scale_boxes,
    to_box_frame,
)
from mtc.geometry.boxes import (boxes_holding_points_torch, first_containing_box_torch,
                                first_points_in_boxes_torch, points_in_boxes_torch)

finite = dict(allow_nan=False, allow_infinity=False)
box_strategy = st.tuples(
    st.floats(-5, 5, **finite), st.floats(-5, 5, **finite), st.floats(-2, 2, **finite),
    st.floats(0.05, 3, **finite), st.floats(0.05, 3, **finite), st.floats(0.05, 3, **finite),
    st.floats(-4, 4, **finite),
).map(lambda t: np.array(t, dtype=np.float64))


def test_corners_of_axis_aligned_box_follow_documented_order():
    box = np.array([1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0])
    corners = box_corners(box)
    expected = np.array([[0, 0, 0], [2, 0, 0], [2, 4, 0], [0, 4, 0],
                         [0, 0, 6], [2, 0, 6], [2, 4, 6], [0, 4, 6]], dtype=float) + [0, 0, 0]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_yaw_turns_heading_counter_clockwise():
    # dx along the heading: at yaw = 90 degrees the long side points along +y.
    box = np.array([0.0, 0.0, 0.0, 4.0, 1.0, 1.0, math.pi / 2])
    corners = box_corners(box)
    np.testing.assert_allclose(np.ptp(corners, 0), [1.0, 4.0, 1.0], atol=1e-12)
    front = corners[[1, 2, 5, 6]].mean(0)  # the +x face of the box frame
    np.testing.assert_allclose(front, [0, 2, 0], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(box_strategy, st.lists(st.tuples(st.floats(-6, 6, **finite), st.floats(-6, 6, **finite),
                                        st.floats(-3, 3, **finite)), min_size=1, max_size=20))
def test_box_frame_round_trip_and_containment(box, raw_points):
    points = np.array(raw_points)
    local = to_box_frame(points, box)
    np.testing.assert_allclose(from_box_frame(local, box), points, atol=1e-9)
    inside = (np.abs(local) <= box[3:6] / 2).all(1)
    np.testing.assert_array_equal(points_in_boxes(points, box[None])[:, 0], inside)


def test_numba_and_torch_paths_agree_on_many_points():
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(5000, 3, generator=generator) * 6 - 3
    boxes = torch.cat([torch.rand(17, 3, generator=generator) * 4 - 2, torch.rand(17, 3, generator=generator) * 2 + 0.1,
                       torch.rand(17, 1, generator=generator) * 6 - 3], 1)
    fast = points_in_boxes(points, boxes)
    reference = points_in_boxes_torch(points, boxes)
    assert fast.shape == (5000, 17) and fast.dtype == torch.bool
    assert torch.equal(fast, reference)
    assert 0 < fast.sum() < fast.numel()  # the case is not trivial


def random_points_and_boxes(seed: int, num_points: int = 3000, num_boxes: int = 40, dtype=torch.float32):
    generator = torch.Generator().manual_seed(seed)
    points = (torch.rand(num_points, 3, generator=generator, dtype=dtype) * 6 - 3)
    boxes = torch.cat([torch.rand(num_boxes, 3, generator=generator, dtype=dtype) * 4 - 2,
                       torch.rand(num_boxes, 3, generator=generator, dtype=dtype) * 2 + 0.1,
                       torch.rand(num_boxes, 1, generator=generator, dtype=dtype) * 6 - 3], 1)
    return points, boxes


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_selections_equal_their_torch_twins_and_the_containment_matrix(dtype):
    points, boxes = random_points_and_boxes(3, dtype=dtype)
    points[torch.arange(3), torch.arange(3)] = float("nan")  # a NaN coordinate is in no box, on either path
    inside = points_in_boxes(points, boxes)
    assert torch.equal(inside, points_in_boxes_torch(points, boxes)) and not inside[:3].any()
    for function, twin, extra in ((first_containing_box, first_containing_box_torch, ()),
                                  (boxes_holding_points, boxes_holding_points_torch, (25,)),
                                  (first_points_in_boxes, first_points_in_boxes_torch, (20,))):
        fast, reference = function(points, boxes, *extra, eps=0.05), twin(points, boxes, *extra, eps=0.05)
        for a, b in zip(fast if isinstance(fast, tuple) else (fast,), reference if isinstance(reference, tuple)
                        else (reference,)):
            assert a.dtype == b.dtype and torch.equal(a, b), function.__name__
    in_any, first = first_containing_box(points, boxes)
    assert torch.equal(in_any, inside.any(1))
    assert torch.equal(first[in_any], inside.int().argmax(1)[in_any]) and (first[~in_any] == 0).all()
    assert torch.equal(boxes_holding_points(points, boxes, 25), inside.sum(0) >= 25)
    assert boxes_holding_points(points, boxes, 0).all()
    index, count = first_points_in_boxes(points, boxes, 20)
    assert torch.equal(count, inside.sum(0)) and (count < 20).any() and (count > 20).any()  # both cases occur
    for j in range(boxes.shape[0]):
        members = inside[:, j].nonzero()[:, 0][:20]
        assert torch.equal(index[j, :len(members)], members) and (index[j, len(members):] == -1).all()


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_inputs_are_tested_as_their_float32_values(dtype):
    # Under mixed precision a box may arrive in half precision; the compiled kernels take float32.
    points, boxes = (t.to(dtype) for t in random_points_and_boxes(3))
    widened = points.float(), boxes.float()
    assert torch.equal(points_in_boxes(points, boxes), points_in_boxes(*widened))
    for function, extra in ((first_containing_box, ()), (boxes_holding_points, (25,)), (first_points_in_boxes, (20,))):
        for a, b in zip(*(result if isinstance(result, tuple) else (result,)
                          for result in (function(points, boxes, *extra), function(*widened, *extra)))):
            assert torch.equal(a, b), function.__name__


def test_the_compiled_selections_on_empty_inputs():
    points, boxes = random_points_and_boxes(4, num_points=5, num_boxes=3)
    for p, b in ((points[:0], boxes), (points, boxes[:0])):
        for function, twin, extra in ((first_containing_box, first_containing_box_torch, ()),
                                      (boxes_holding_points, boxes_holding_points_torch, (1,)),
                                      (first_points_in_boxes, first_points_in_boxes_torch, (4,))):
            fast, reference = function(p, b, *extra), twin(p, b, *extra)
            for x, y in zip(fast if isinstance(fast, tuple) else (fast,),
                            reference if isinstance(reference, tuple) else (reference,)):
                assert x.shape == y.shape and torch.equal(x, y), function.__name__
    with pytest.raises(ValueError, match="limit must be a positive integer"):
        first_points_in_boxes(points, boxes, 0)
    with pytest.raises(ValueError, match=r"\(N, 3\+\) points and \(M, 7\) boxes"):
        first_containing_box(points[None], boxes[None])


def test_points_in_boxes_batched_and_chunked():
    generator = torch.Generator().manual_seed(1)
    points = torch.rand(3, 400, 3, generator=generator) * 4 - 2
    boxes = torch.cat([torch.rand(3, 9, 3, generator=generator) * 2 - 1, torch.rand(3, 9, 3, generator=generator) + 0.5,
                       torch.rand(3, 9, 1, generator=generator) * 6], -1)
    full = points_in_boxes(points, boxes)
    chunked = points_in_boxes_torch(points, boxes, chunk_elements=100)
    assert full.shape == (3, 400, 9)
    assert torch.equal(full, chunked)
    for b in range(3):
        assert torch.equal(full[b], points_in_boxes(points[b], boxes[b]))


def test_faces_are_inside_and_eps_grows_boxes():
    # Faces count as inside: exactly for an axis-aligned box, to rounding for a rotated one.
    aligned = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]], dtype=torch.float64)
    assert points_in_boxes(box_corners(aligned)[0], aligned).all()
    rotated = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3]], dtype=torch.float64)
    assert points_in_boxes(box_corners(rotated)[0], rotated, eps=1e-9).all()
    outside = torch.tensor([[1.05, 0.0, 0.0]])
    axis_box = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    assert not points_in_boxes(outside, axis_box).any()
    assert points_in_boxes(outside, axis_box, eps=0.1).all()


def test_geometric_features_distances_to_faces():
    box = np.array([[1.0, 1.0, 1.0, 2.0, 4.0, 6.0, math.pi / 2]])
    # A point 0.5 along the heading (which is +y in the world at yaw 90 degrees) from the centre.
    point = np.array([[[1.0, 1.5, 1.0]]])
    features = geometric_features(point, box)[0, 0]
    np.testing.assert_allclose(features[:3], [0.5, 0, 0], atol=1e-12)
    np.testing.assert_allclose(features[3:], [0.5, 1.5, 2, 2, 3, 3], atol=1e-12)
    # Outside a face the distance to it turns negative.
    far = geometric_features(np.array([[[1.0, 3.0, 1.0]]]), box)[0, 0]
    assert far[3] == pytest.approx(-1.0)


def test_geometric_features_are_differentiable_in_boxes():
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.2]], requires_grad=True)
    points = torch.randn(1, 50, 3)
    geometric_features(points, boxes).square().sum().backward()
    assert boxes.grad is not None and torch.isfinite(boxes.grad).all() and boxes.grad.abs().sum() > 0


def test_enlarge_ratio_and_margin():
    box = np.array([[0, 0, 0, 1.0, 2.0, 3.0, 0.5]])
    np.testing.assert_allclose(enlarge_boxes(box, ratio=1.5)[0, 3:6], [1.5, 3.0, 4.5])
    np.testing.assert_allclose(enlarge_boxes(box, margin=0.25)[0, 3:6], [1.5, 2.5, 3.5])
    np.testing.assert_allclose(enlarge_boxes(box, ratio=2, margin=0.5)[0, 3:6], [3, 5, 7])
    with pytest.raises(ValueError, match="ratio"):
        enlarge_boxes(box, ratio=0)


@settings(max_examples=40, deadline=None)
@given(box_strategy, st.floats(-1, 1, **finite), st.floats(0.8, 1.2, **finite))
def test_box_transforms_move_corners_like_points(box, angle, factor):
    corners = box_corners(box)
    flipped = corners * [-1, 1, 1]
    np.testing.assert_allclose(np.sort(box_corners(flip_boxes_x(box)), 0), np.sort(flipped, 0), atol=1e-9)
    rotation = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    np.testing.assert_allclose(box_corners(rotate_boxes_z(box, angle)), corners @ rotation.T, atol=1e-9)
    np.testing.assert_allclose(box_corners(scale_boxes(box, factor)), corners * factor, atol=1e-9)


def test_axis_aligned_extent_of_rotated_box():
    box = np.array([[0, 0, 0, 2.0, 2.0, 1.0, math.pi / 4]])
    extent = boxes_to_axis_aligned(box)[0]
    np.testing.assert_allclose(extent, [-math.sqrt(2), -math.sqrt(2), -0.5, math.sqrt(2), math.sqrt(2), 0.5], atol=1e-12)


def test_wrong_shapes_are_named():
    with pytest.raises(ValueError, match="boxes must have a last dimension of 7"):
        box_corners(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="points must have at least 3 channels"):
        points_in_boxes(np.zeros((3, 2)), np.zeros((1, 7)))


def test_numpy_scalars_keep_their_shape():
    from mtc.geometry import rotation_z

    assert rotation_z(np.array(0.3)).shape == (3, 3)
    assert isinstance(rotation_z(np.array([0.3, 0.1])), np.ndarray)

"""3D NMS against VoteNet's nms_3d_faster(_samecls), and the per-class proposal expansion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.geometry import batched_nms_3d, box3d_iou, boxes_to_axis_aligned, nms_3d, per_class_proposals


def votenet_nms_3d_faster_samecls(boxes: np.ndarray, overlap_threshold: float,
                                  same_class: bool = True) -> list[int]:
    """VoteNet's utils/nms.py ``nms_3d_faster_samecls`` (``old_type=False``), transcribed;
    ``boxes`` (K, 8) = [x1, y1, z1, x2, y2, z2, score, cls]. With ``same_class=False`` it is
    ``nms_3d_faster`` (no class test). The stable sort pins the references' tie order."""
    x1, y1, z1, x2, y2, z2, score, cls = (boxes[:, i] for i in range(8))
    area = (x2 - x1) * (y2 - y1) * (z2 - z1)
    order = np.argsort(score, kind="stable")
    pick = []
    while order.size != 0:
        last = order.size
        i = order[-1]
        pick.append(int(i))
        rest = order[:last - 1]
        xx1, yy1, zz1 = np.maximum(x1[i], x1[rest]), np.maximum(y1[i], y1[rest]), np.maximum(z1[i], z1[rest])
        xx2, yy2, zz2 = np.minimum(x2[i], x2[rest]), np.minimum(y2[i], y2[rest]), np.minimum(z2[i], z2[rest])
        inter = np.maximum(0, xx2 - xx1) * np.maximum(0, yy2 - yy1) * np.maximum(0, zz2 - zz1)
        o = inter / (area[i] + area[rest] - inter)
        if same_class:
            o = o * (cls[i] == cls[rest])
        order = np.delete(order, np.concatenate(([last - 1], np.where(o > overlap_threshold)[0])))
    return pick


def random_scene(rng: np.random.Generator, k: int, num_classes: int = 3):
    boxes = np.concatenate([rng.uniform(-1.5, 1.5, (k, 3)), rng.uniform(0.3, 1.5, (k, 3)),
                            rng.uniform(-np.pi, np.pi, (k, 1))], 1)
    scores = rng.permutation(k).astype(np.float64) / k + rng.uniform(0, 1e-3, k)  # distinct
    return boxes, scores, rng.integers(0, num_classes, k)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("threshold", [0.25, 0.5, 0.05])
def test_matches_votenet_per_class(seed, threshold):
    rng = np.random.default_rng(seed)
    boxes, scores, labels = random_scene(rng, 120)
    extents = boxes_to_axis_aligned(boxes)
    packed = np.concatenate([extents, scores[:, None], labels[:, None]], 1)
    expected = votenet_nms_3d_faster_samecls(packed, threshold)
    kept = nms_3d(boxes, scores, labels, threshold)
    assert kept.tolist() == expected
    if threshold < 0.5:
        assert len(expected) < len(boxes)  # something was suppressed


@pytest.mark.parametrize("seed", range(3))
def test_class_agnostic_matches_votenet_nms_3d_faster(seed):
    rng = np.random.default_rng(10 + seed)
    boxes, scores, labels = random_scene(rng, 80)
    extents = boxes_to_axis_aligned(boxes)
    expected = votenet_nms_3d_faster_samecls(np.concatenate([extents, scores[:, None], labels[:, None]], 1),
                                             0.25, same_class=False)
    assert nms_3d(boxes, scores, None, 0.25).tolist() == expected


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.integers(0, 40), st.integers(0, 2 ** 31), st.sampled_from(["axis_aligned", "rotated"]))
def test_greedy_definition_property(k, seed, mode):
    # Kept boxes: no two of a class above the threshold; every removed box overlaps a kept,
    # higher-ranked box of its class above it; kept indices come by descending score.
    rng = np.random.default_rng(seed)
    boxes, scores, labels = random_scene(rng, k, num_classes=2)
    scores = np.round(scores, 1)  # plenty of ties
    kept = nms_3d(boxes, scores, labels, 0.25, mode=mode)
    if mode == "axis_aligned":
        extents = boxes_to_axis_aligned(boxes)
        from mtc.geometry import axis_aligned_iou
        iou = axis_aligned_iou(extents, extents)
    else:
        iou = box3d_iou(boxes, boxes)
    same = labels[:, None] == labels[None, :]
    rank = {int(i): r for r, i in enumerate(np.lexsort((-np.arange(k), -scores)))}  # ties: larger index first
    assert [rank[int(i)] for i in kept] == sorted(rank[int(i)] for i in kept)
    for i in kept:
        for j in kept:
            if i != j and same[i, j]:
                assert iou[i, j] <= 0.25
    for j in set(range(k)) - set(kept.tolist()):
        assert any(same[i, j] and iou[i, j] > 0.25 and rank[int(i)] < rank[j] for i in kept)


def test_threshold_is_strict_and_ties_take_the_larger_index():
    # Axis-aligned boxes: b holds a inside and has 4x its volume, so their IoU is exactly 0.25.
    a = [0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 0.0]
    b = [1.0, 1.0, 0.5, 2.0, 2.0, 1.0, 0.0]
    boxes = torch.tensor([a, b], dtype=torch.float64)
    scores = torch.tensor([0.9, 0.8], dtype=torch.float64)
    assert nms_3d(boxes, scores, None, 0.25).tolist() == [0, 1]        # 0.25 is not > 0.25
    assert nms_3d(boxes, scores, None, 0.2499).tolist() == [0]
    tied = torch.tensor([0.5, 0.5], dtype=torch.float64)
    assert nms_3d(boxes, tied, None, 0.2).tolist() == [1]               # VoteNet pops the last index
    assert nms_3d(boxes, scores, torch.tensor([0, 1]), 0.2).tolist() == [0, 1]  # other class: kept


def test_rotated_mode_uses_the_rotated_iou():
    # Two thin boxes crossing like an X: their axis-aligned extents coincide, the boxes hardly overlap.
    a = [0.0, 0.0, 0.0, 2.0, 0.1, 1.0, np.pi / 4]
    b = [0.0, 0.0, 0.0, 2.0, 0.1, 1.0, -np.pi / 4]
    boxes, scores = np.array([a, b]), np.array([0.9, 0.8])
    assert nms_3d(boxes, scores, mode="axis_aligned").tolist() == [0]
    assert nms_3d(boxes, scores, mode="rotated").tolist() == [0, 1]


def test_empty_and_numpy_and_batched():
    assert nms_3d(np.zeros((0, 7)), np.zeros(0)).shape == (0,)
    rng = np.random.default_rng(3)
    scenes = [random_scene(rng, 30) for _ in range(3)]
    boxes = torch.from_numpy(np.stack([s[0] for s in scenes]))
    scores = torch.from_numpy(np.stack([s[1] for s in scenes]))
    labels = torch.from_numpy(np.stack([s[2] for s in scenes]))
    valid = torch.rand(3, 30, generator=torch.Generator().manual_seed(0)) > 0.3
    kept = batched_nms_3d(boxes, scores, labels, valid)
    for scene in range(3):
        index = torch.nonzero(valid[scene]).squeeze(1)
        expected = index[nms_3d(boxes[scene, index], scores[scene, index], labels[scene, index])]
        assert kept[scene].tolist() == expected.tolist()
        assert bool(valid[scene, kept[scene]].all())


def test_per_class_proposals_follow_votenet():
    boxes = torch.arange(4 * 7, dtype=torch.float64).reshape(4, 7)
    boxes[:, 3:6] = 1.0
    objectness = torch.tensor([0.9, 0.05, 0.6, 0.3], dtype=torch.float64)
    probs = torch.tensor([[0.7, 0.3], [0.5, 0.5], [0.1, 0.9], [0.2, 0.8]], dtype=torch.float64)
    out_boxes, out_scores, out_labels = per_class_proposals(boxes, objectness, probs, keep=torch.tensor([3, 0, 1]))
    # Box 1 is kept by NMS but its objectness is not > 0.05; box 2 was suppressed.
    assert out_labels.tolist() == [0, 0, 1, 1]
    torch.testing.assert_close(out_boxes, boxes[[0, 3, 0, 3]])
    expected_scores = torch.tensor([0.9 * 0.7, 0.3 * 0.2, 0.9 * 0.3, 0.3 * 0.8], dtype=torch.float64)
    torch.testing.assert_close(out_scores, expected_scores)
    mask = torch.tensor([True, False, True, False])
    _, scores_mask, labels_mask = per_class_proposals(boxes, objectness, probs, keep=mask, score_threshold=0.0)
    assert labels_mask.tolist() == [0, 0, 1, 1]
    torch.testing.assert_close(scores_mask, torch.tensor([0.63, 0.06, 0.27, 0.54], dtype=torch.float64))
    numpy_out = per_class_proposals(boxes.numpy(), objectness.numpy(), probs.numpy())
    assert isinstance(numpy_out[0], np.ndarray) and numpy_out[0].shape == (6, 7)


def test_bad_input_is_a_clear_error():
    boxes = np.zeros((3, 7))
    boxes[:, 3:6] = 1
    with pytest.raises(ValueError, match="scores must have shape"):
        nms_3d(boxes, np.zeros(2))
    with pytest.raises(ValueError, match="labels must have shape"):
        nms_3d(boxes, np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="mode"):
        nms_3d(boxes, np.zeros(3), mode="bev")
    with pytest.raises(ValueError, match="scores contain NaN"):
        nms_3d(boxes, np.array([0.1, np.nan, 0.2]))
    bad = boxes.copy()
    bad[0, 5] = -1
    with pytest.raises(ValueError, match="negative sizes"):
        nms_3d(bad, np.zeros(3))
    with pytest.raises(ValueError, match="scene 0"):
        batched_nms_3d(torch.from_numpy(bad)[None], torch.zeros(1, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="keep indices"):
        per_class_proposals(boxes, np.ones(3), np.ones((3, 2)), keep=[5])

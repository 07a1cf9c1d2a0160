"""SUN RGB-D detection AP: analytic cases, VoteNet's matching details, a naive reference, bad input."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.data.classes import CLASS_NAMES
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.evaluation import MAP_IOU_THRESHOLDS, EvaluationInputError, evaluate_detections, threshold_key, voc_ap
from mtc.geometry import box3d_iou_aligned

_spec = importlib.util.spec_from_file_location(
    "bench_evaluation", Path(__file__).resolve().parents[1] / "scripts" / "bench_evaluation.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

UNIT = [0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]


def box(x=0.0, y=0.0, z=0.5, dx=1.0, dy=1.0, dz=1.0, yaw=0.0):
    return [x, y, z, dx, dy, dz, yaw]


def scene(boxes, labels, scores=None):
    out = {"boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7), "labels": np.array(labels, dtype=np.int64)}
    if scores is not None:
        out["scores"] = np.array(scores, dtype=np.float64)
    return out


# -- the definition, case by case --------------------------------------------------------------

def test_default_thresholds_are_the_papers_fifteen():
    assert len(MAP_IOU_THRESHOLDS) == 15
    np.testing.assert_allclose(MAP_IOU_THRESHOLDS, np.arange(0.25, 0.951, 0.05), atol=1e-12)
    assert MAP_IOU_THRESHOLDS[9] == 0.7


def test_a_threshold_finer_than_a_hundredth_keeps_its_digits_in_the_keys():
    preds, gts = good_pair()
    flat = evaluate_detections(preds, gts, iou_thresholds=(0.125, 0.5)).to_flat_dict()
    assert "AP@0.125" in flat and "AP@0.50" in flat and "AP@0.12" not in flat
    assert [threshold_key(t) for t in MAP_IOU_THRESHOLDS[:3]] == ["0.25", "0.30", "0.35"]


def test_perfect_detections_give_ap_one():
    preds = [scene([UNIT, box(x=3)], [0, 1], [0.9, 0.8]), scene([box(y=2)], [0], [0.7])]
    gts = [scene([UNIT, box(x=3)], [0, 1]), scene([box(y=2)], [0])]
    result = evaluate_detections(preds, gts, ("a", "b"))
    np.testing.assert_allclose(result.ap, 1.0)
    np.testing.assert_allclose(result.recall, 1.0)
    assert result.map == pytest.approx(1.0)
    assert result.num_gt.tolist() == [2, 1] and result.num_predictions.tolist() == [2, 1]


def test_false_positive_ranked_first_halves_ap():
    # Ranked: FP, TP  -> precision [0, 1/2], recall [0, 1]; envelope 1/2 over recall (0, 1].
    preds = [scene([box(x=5), UNIT], [0, 0], [0.9, 0.5])]
    gts = [scene([UNIT], [0])]
    result = evaluate_detections(preds, gts, ("a",), iou_thresholds=(0.5,))
    assert result.ap[0, 0] == pytest.approx(0.5)
    assert result.recall[0, 0] == pytest.approx(1.0)


def test_recall_and_ap_with_a_missed_object():
    # Two GT, one perfect detection: recall 1/2 and AP 1/2 (precision 1 up to recall 1/2).
    preds = [scene([UNIT], [0], [0.9])]
    gts = [scene([UNIT, box(x=4)], [0, 0])]
    result = evaluate_detections(preds, gts, ("a",), (0.25,))
    assert result.ap[0, 0] == pytest.approx(0.5)
    assert result.recall[0, 0] == pytest.approx(0.5)


def test_a_taken_gt_makes_the_duplicate_a_false_positive_without_fallback():
    # GT A at x=0, GT B at x=0.8 (overlapping). Both detections sit nearest to A; the second
    # one also overlaps B above the threshold, but VoteNet does not fall back to the second-best GT.
    gt_a, gt_b = UNIT, box(x=0.8)
    det_1, det_2 = box(x=0.05), box(x=0.3)
    assert box3d_iou_aligned(np.array(det_2), np.array(gt_b)) > 0.25
    assert box3d_iou_aligned(np.array(det_2), np.array(gt_a)) > box3d_iou_aligned(np.array(det_2), np.array(gt_b))
    preds = [scene([det_1, det_2], [0, 0], [0.9, 0.8])]
    gts = [scene([gt_a, gt_b], [0, 0])]
    result = evaluate_detections(preds, gts, ("a",), (0.25,))
    # Ranked TP, FP: precision [1, 1/2], recall [1/2, 1/2] -> AP 1/2, recall 1/2.
    assert result.ap[0, 0] == pytest.approx(0.5)
    assert result.recall[0, 0] == pytest.approx(0.5)


def test_ties_in_iou_take_the_first_gt():
    # Two identical GT boxes: both detections pick the first, so the second detection is a FP.
    preds = [scene([UNIT, UNIT], [0, 0], [0.9, 0.8])]
    gts = [scene([UNIT, UNIT], [0, 0])]
    result = evaluate_detections(preds, gts, ("a",), (0.5,))
    assert result.recall[0, 0] == pytest.approx(0.5)
    assert result.ap[0, 0] == pytest.approx(0.5)


def test_threshold_is_strict():
    det, gt = np.array(box(x=0.3, yaw=0.2)), np.array(UNIT)
    iou = float(box3d_iou_aligned(det, gt, dtype=np.float64))
    preds, gts = [scene([det], [0], [1.0])], [scene([gt], [0])]
    at = evaluate_detections(preds, gts, ("a",), (iou,))
    below = evaluate_detections(preds, gts, ("a",), (np.nextafter(iou, 0),))
    assert at.ap[0, 0] == 0.0       # IoU == threshold is not a TP (VoteNet: ovmax > ovthresh)
    assert below.ap[0, 0] == 1.0


def test_detections_only_match_their_own_scene_and_class():
    preds = [scene([UNIT], [1], [0.9]), scene([], [], [])]
    gts = [scene([], []), scene([UNIT], [1])]
    result = evaluate_detections(preds, gts, ("a", "b"), (0.25,))
    assert result.ap[0, 1] == 0.0 and math.isnan(result.ap[0, 0])
    wrong_class = evaluate_detections([scene([UNIT], [0], [0.9])], [scene([UNIT], [1])], ("a", "b"), (0.25,))
    assert wrong_class.ap[0, 1] == 0.0


def test_classes_without_gt_are_nan_and_left_out_of_the_means():
    preds = [scene([UNIT, box(x=3)], [0, 2], [0.9, 0.8])]
    gts = [scene([UNIT, box(x=6)], [0, 1])]
    result = evaluate_detections(preds, gts, ("a", "b", "c"), (0.25, 0.5))
    assert math.isnan(result.ap[0, 2]) and math.isnan(result.recall[1, 2])   # no GT of "c"
    assert result.ap[0, 1] == 0.0                                          # GT, no detection
    np.testing.assert_allclose(result.mean_ap, [0.5, 0.5])
    assert result.map == pytest.approx(0.5)
    flat = result.to_flat_dict()
    assert flat["AP@0.25"] == pytest.approx(0.5) and math.isnan(flat["AP@0.50/c"])
    assert flat["mAP/a"] == pytest.approx(1.0) and flat["AR@0.25/b"] == 0.0
    assert result.ap_at(0.5, "a") == 1.0 and result.ap_at(0.25) == pytest.approx(0.5)


def test_empty_inputs_are_valid():
    empty = evaluate_detections([scene([], [], [])] * 3, [scene([], [])] * 3)
    assert np.isnan(empty.ap).all() and math.isnan(empty.map)
    no_predictions = evaluate_detections([{"boxes": np.zeros((0, 7)), "scores": [], "labels": []}],
                                         [scene([UNIT], [4])])
    assert no_predictions.ap[:, 4].tolist() == [0.0] * 15
    assert evaluate_detections([], []).num_gt.sum() == 0


def test_map_is_the_mean_over_thresholds_of_the_class_means():
    preds, gts = bench.synthetic_set(30, seed=4)
    result = evaluate_detections(preds, gts)
    evaluated = result.num_gt > 0
    np.testing.assert_allclose(result.mean_ap, result.ap[:, evaluated].mean(1))
    assert result.map == pytest.approx(result.mean_ap.mean())
    np.testing.assert_allclose(result.class_map, result.ap.mean(0))
    assert result.ap_at(0.25) > result.ap_at(0.5) > result.ap_at(0.75)  # the synthetic set is noisy


# -- against the naive VoteNet-style reference ----------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_the_naive_reference(seed):
    preds, gts = bench.synthetic_set(25, predictions=40, seed=seed)
    fast = evaluate_detections(preds, gts)
    naive = bench.naive_evaluate(preds, gts)
    np.testing.assert_allclose(fast.ap, naive["ap"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.recall, naive["recall"], rtol=0, atol=1e-12)


def test_matches_the_naive_reference_with_tied_scores():
    preds, gts = bench.synthetic_set(20, predictions=30, seed=7)
    for p in preds:
        p["scores"] = np.round(p["scores"] * 4) / 4   # five score values: many ties across scenes
    fast = evaluate_detections(preds, gts, iou_thresholds=(0.25, 0.5))
    naive = bench.naive_evaluate(preds, gts, iou_thresholds=(0.25, 0.5))
    np.testing.assert_allclose(fast.ap, naive["ap"], rtol=0, atol=1e-12)


def test_tied_scores_rank_by_scene_order_whatever_the_scenes_input_order():
    """A DDP validation gathers the scenes rank by rank; mtc-eval reads them in dataset order."""
    preds, gts = bench.synthetic_set(20, predictions=30, seed=7)
    for p in preds:
        p["scores"] = np.round(p["scores"] * 4) / 4
    ids = [f"{i:06d}" for i in range(20)]
    reference = evaluate_detections(preds, gts, iou_thresholds=(0.25, 0.5))
    order = np.random.default_rng(0).permutation(20)
    shuffled = ([preds[i] for i in order], [gts[i] for i in order])
    assert not np.array_equal(evaluate_detections(*shuffled, iou_thresholds=(0.25, 0.5)).ap, reference.ap)
    for keys in ([ids[i] for i in order], [int(ids[i]) for i in order]):   # text or numbers rank alike
        again = evaluate_detections(*shuffled, iou_thresholds=(0.25, 0.5), scene_order=keys)
        np.testing.assert_array_equal(again.ap, reference.ap)
    np.testing.assert_array_equal(evaluate_detections(preds, gts, iou_thresholds=(0.25, 0.5), scene_order=ids).ap,
                                  reference.ap)
    with pytest.raises(EvaluationInputError, match="one key per scene"):
        evaluate_detections(preds, gts, scene_order=ids[:3])


def test_scene_keys_are_numbers_when_every_id_is_one_and_must_differ():
    from mtc.evaluation import scene_keys

    np.testing.assert_array_equal(scene_keys(["000201", "12", 7, 3.0]), [201.0, 12.0, 7.0, 3.0])
    assert scene_keys(["99", "kitchen"]).dtype.kind == "U"   # all as text then: '99' after '100'
    for bad, message in ((["7", "007"], "must differ"), ([12.5], "not an integer"), ([2 ** 53], "too large")):
        with pytest.raises(EvaluationInputError, match=message):
            scene_keys(bad)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(1, 6), st.integers(0, 12), st.integers(0, 2 ** 31), st.integers(1, 3))
def test_matches_the_naive_reference_property(num_scenes, predictions, seed, num_classes):
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for _ in range(num_scenes):
        m = int(rng.integers(0, 4))
        gt_boxes = np.concatenate([rng.uniform(-1, 1, (m, 3)), rng.uniform(0.5, 1.5, (m, 3)),
                                   rng.uniform(-3, 3, (m, 1))], 1)
        source = rng.integers(0, max(m, 1), predictions)
        pred_boxes = (gt_boxes[source] if m else np.zeros((predictions, 7))) + rng.normal(0, 0.2, (predictions, 7))
        pred_boxes[:, 3:6] = np.abs(pred_boxes[:, 3:6]) + 0.1
        preds.append({"boxes": pred_boxes, "scores": rng.integers(0, 5, predictions) / 4.0,
                      "labels": rng.integers(0, num_classes, predictions)})
        gts.append({"boxes": gt_boxes, "labels": rng.integers(0, num_classes, m)})
    names = tuple("abc"[:num_classes])
    fast = evaluate_detections(preds, gts, names, (0.1, 0.25, 0.5))
    naive = bench.naive_evaluate(preds, gts, names, (0.1, 0.25, 0.5))
    np.testing.assert_allclose(fast.ap, naive["ap"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.recall, naive["recall"], rtol=0, atol=1e-12)


def test_voc_ap_matches_the_loop_version():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 50):
        tp = rng.random(n) < 0.5
        tp_cum = np.cumsum(tp).astype(float)
        rec, prec = tp_cum / max(1, tp.sum() + 2), tp_cum / np.arange(1, n + 1)
        assert voc_ap(rec, prec) == pytest.approx(bench.naive_voc_ap(rec.tolist(), prec.tolist()), abs=1e-15)
    stacked = voc_ap(np.stack([rec, rec]), np.stack([prec, prec / 2]))
    np.testing.assert_allclose(stacked, [voc_ap(rec, prec), voc_ap(rec, prec / 2)])


def test_torch_inputs_on_any_layout_give_the_same_result():
    preds, gts = bench.synthetic_set(10, seed=5)
    expected = evaluate_detections(preds, gts)
    as_torch = [{k: torch.from_numpy(v) for k, v in p.items()} for p in preds]
    gts_torch = [{k: torch.from_numpy(v) for k, v in g.items()} for g in gts]
    got = evaluate_detections(as_torch, gts_torch)
    np.testing.assert_array_equal(got.ap, expected.ap)


def test_real_sunrgbd_annotations_detected_perfectly(sunrgbd_mini):
    # The 4 real scenes' GT boxes as predictions (scores by order) give AP 1 for every class
    # present, at every threshold; each box moved by 0.3 m along its heading loses the high ones.
    reader = SUNRGBDReader(sunrgbd_mini)
    gts = [{"boxes": (labels := reader.read_labels(s)).boxes, "labels": labels.labels}
           for s in reader.scene_ids("train") + reader.scene_ids("val")]
    assert sum(len(g["labels"]) for g in gts) > 0
    preds = [{"boxes": g["boxes"], "labels": g["labels"], "scores": np.linspace(1, 0.5, len(g["labels"]))}
             for g in gts]
    result = evaluate_detections(preds, gts)
    present = result.num_gt > 0
    np.testing.assert_allclose(result.ap[:, present], 1.0)
    assert np.isnan(result.ap[:, ~present]).all()
    moved = []
    for p in preds:
        boxes = p["boxes"].astype(np.float64).copy()
        boxes[:, 0] += 0.3 * np.cos(boxes[:, 6])
        boxes[:, 1] += 0.3 * np.sin(boxes[:, 6])
        moved.append({**p, "boxes": boxes})
    shifted = evaluate_detections(moved, gts)
    assert shifted.ap_at(0.95) == 0.0 and shifted.map < 1.0
    naive = bench.naive_evaluate(moved, gts)
    np.testing.assert_allclose(shifted.ap, naive["ap"], atol=1e-12)


# -- bad input ---------------------------------------------------------------------------------

def good_pair():
    return [scene([UNIT], [0], [0.5]), scene([UNIT], [1], [0.5])], [scene([UNIT], [0]), scene([UNIT], [1])]


@pytest.mark.parametrize("mutate, message", [
    (lambda p, g: p[1].update(boxes=np.zeros((1, 6))), r"preds\[1\]\['boxes'\] must have shape \(K, 7\)"),
    (lambda p, g: p[1].update(scores=np.zeros(2)), r"preds\[1\]\['scores'\] must have shape \(1,\)"),
    (lambda p, g: p[1]["boxes"].__setitem__((0, 2), np.nan), r"preds\[1\]\['boxes'\] contains NaN"),
    (lambda p, g: g[1]["boxes"].__setitem__((0, 4), -1.0), r"gts\[1\]\['boxes'\] has negative sizes"),
    (lambda p, g: p[0].update(labels=np.array([10])), r"preds\[0\]\['labels'\] out of range"),
    (lambda p, g: g[0].update(labels=np.array([-1])), r"gts\[0\]\['labels'\] out of range"),
    (lambda p, g: p[1].update(labels=np.array([0.5])), r"preds\[1\]\['labels'\] must be integers"),
    (lambda p, g: p[1].update(scores=np.array([np.inf])), r"preds\[1\]\['scores'\] contains NaN or infinite"),
    (lambda p, g: p[0].pop("scores"), r"preds\[0\] is missing the field 'scores'"),
    (lambda p, g: g.pop(), r"same scenes: got 2 prediction scenes and 1 ground-truth"),
    (lambda p, g: p.__setitem__(0, [1, 2]), r"preds\[0\] must be a dict"),
    (lambda p, g: g[0].update(boxes=np.array([["a"] * 7])), r"gts\[0\]\['boxes'\] must be numeric"),
])
def test_bad_input_names_the_scene_and_field(mutate, message):
    preds, gts = good_pair()
    mutate(preds, gts)
    with pytest.raises(EvaluationInputError, match=message):
        evaluate_detections(preds, gts)
    assert issubclass(EvaluationInputError, ValueError)


def test_bad_arguments():
    preds, gts = good_pair()
    with pytest.raises(EvaluationInputError, match="iou_thresholds"):
        evaluate_detections(preds, gts, iou_thresholds=(0.25, 1.5))
    with pytest.raises(EvaluationInputError, match="duplicates"):
        evaluate_detections(preds, gts, iou_thresholds=(0.25, 0.25))
    with pytest.raises(EvaluationInputError, match="class_names"):
        evaluate_detections(preds, gts, class_names=("a", "a"))
    with pytest.raises(EvaluationInputError, match="list with one dict per scene"):
        evaluate_detections(preds[0], gts)
    assert evaluate_detections(preds, gts, CLASS_NAMES).class_names == CLASS_NAMES


# -- precision-recall curves (return_curves=True) ----------------------------------------------

def test_curves_are_the_ranked_precision_and_recall_computed_by_hand():
    # Class a: 3 GT. Detections (given out of rank order): 0.9 exact; 0.8 shifted 0.4 m on the 2nd GT
    # (IoU 0.6 / 1.4 = 0.43: a TP at 0.25, an FP at 0.5); 0.7 far away (FP); 0.6 exact on the 3rd GT.
    # Class b: detections but no GT (no curve); class c: GT but no detection (an empty curve).
    preds = [scene([box(x=20), box(x=4.4), box(x=8), UNIT, box(y=5)], [0, 0, 0, 0, 1], [0.7, 0.8, 0.6, 0.9, 0.5])]
    gts = [scene([UNIT, box(x=4), box(x=8), box(y=9)], [0, 0, 0, 2])]
    result = evaluate_detections(preds, gts, ("a", "b", "c"), iou_thresholds=(0.25, 0.5), return_curves=True)
    low, high = result.curves[("0.25", "a")], result.curves[("0.50", "a")]
    np.testing.assert_allclose(low.scores, [0.9, 0.8, 0.7, 0.6])
    np.testing.assert_allclose(low.recall, [1 / 3, 2 / 3, 2 / 3, 1])
    np.testing.assert_allclose(low.precision, [1, 1, 2 / 3, 3 / 4])
    np.testing.assert_allclose(high.recall, [1 / 3, 1 / 3, 1 / 3, 2 / 3])
    np.testing.assert_allclose(high.precision, [1, 1 / 2, 1 / 3, 1 / 2])
    assert ("0.25", "b") not in result.curves
    assert result.curves[("0.50", "c")].recall.size == 0
    # The curves are the arrays the AP is computed from.
    assert voc_ap(low.recall, low.precision) == pytest.approx(result.ap[0, 0])
    assert voc_ap(high.recall, high.precision) == pytest.approx(result.ap[1, 0])


def test_curves_do_not_change_the_figures_and_are_off_by_default(seed=3):
    rng = np.random.default_rng(seed)
    preds = [scene(np.c_[rng.uniform(0, 4, (6, 3)), rng.uniform(0.5, 1.5, (6, 3)), rng.uniform(-1, 1, 6)],
                   rng.integers(0, 3, 6), rng.uniform(0, 1, 6)) for _ in range(4)]
    gts = [scene(np.c_[rng.uniform(0, 4, (3, 3)), rng.uniform(0.5, 1.5, (3, 3)), rng.uniform(-1, 1, 3)],
                 rng.integers(0, 3, 3)) for _ in range(4)]
    plain = evaluate_detections(preds, gts, ("a", "b", "c"))
    curved = evaluate_detections(preds, gts, ("a", "b", "c"), return_curves=True)
    assert plain.curves is None
    assert plain.to_flat_dict() == pytest.approx(curved.to_flat_dict(), nan_ok=True)
    assert len(curved.curves) == len(MAP_IOU_THRESHOLDS) * int((plain.num_gt > 0).sum())

"""The best-F1 operating point the figures draw each 3D stage's boxes from: analytic cases on the AP's matching."""

from __future__ import annotations

import numpy as np
import pytest

from mtc.evaluation import EvaluationInputError
from mtc.evaluation.operating_point import best_f1_operating_point


def box(x=0.0, y=0.0):
    return [x, y, 0.5, 1.0, 1.0, 1.0, 0.0]


def scene(boxes, labels, scores=None):
    out = {"boxes": np.array(boxes, dtype=np.float64).reshape(-1, 7), "labels": np.array(labels, dtype=np.int64)}
    if scores is not None:
        out["scores"] = np.array(scores, dtype=np.float64)
    return out


GT = [scene([box(0), box(3), box(6)], [0, 0, 0])]
# Ranked: TP, TP, FP, TP, FP -> F1 at k = 1..5: 0.5, 0.8, 0.667, 0.857, 0.75.
PREDS = [scene([box(0), box(3), box(20), box(6), box(30)], [0] * 5, [0.9, 0.8, 0.7, 0.2, 0.1])]


def test_the_best_f1_cut_of_the_ranked_detections():
    point = best_f1_operating_point(PREDS, GT, ("a",))
    assert point.score == 0.2 and point.detections == 4
    assert point.precision == pytest.approx(0.75) and point.recall == pytest.approx(1.0)
    assert point.f1 == pytest.approx(6 / 7) and point.iou_threshold == 0.25


def test_it_moves_with_the_scores_under_a_monotone_rescaling():
    # A Refiner-like calibration (scores x 0.3) ranks the same boxes: same cut, its own threshold.
    scaled = [{**PREDS[0], "scores": PREDS[0]["scores"] * 0.3}]
    point = best_f1_operating_point(scaled, GT, ("a",))
    assert point.score == pytest.approx(0.06) and point.detections == 4


def test_a_threshold_cannot_split_equal_scores():
    # TP 0.9, TP 0.5, FP 0.5 of 2 GT: k = 2 (F1 1) would need to cut between the two 0.5s.
    preds = [scene([box(0), box(3), box(20)], [0, 0, 0], [0.9, 0.5, 0.5])]
    point = best_f1_operating_point(preds, [scene([box(0), box(3)], [0, 0])], ("a",))
    assert point.score == 0.5 and point.detections == 3 and point.f1 == pytest.approx(0.8)


def test_matching_is_the_aps_duplicates_and_wrong_classes_are_false_positives():
    gts = [scene([box(0)], [0]), scene([box(0)], [1])]
    # Scene 0: the GT twice (the second is a duplicate), scene 1: the right box with the wrong class.
    preds = [scene([box(0), box(0)], [0, 0], [0.9, 0.8]), scene([box(0)], [0], [0.85])]
    point = best_f1_operating_point(preds, gts, ("a", "b"))
    assert point.score == 0.9 and point.detections == 1
    assert point.precision == 1.0 and point.recall == 0.5
    # The IoU threshold is strict and configurable: a box shifted by 0.5 m has IoU 1/3.
    shifted = [scene([box(0.5)], [0], [0.9]), scene([], [], [])]
    assert best_f1_operating_point(shifted, gts, ("a", "b"), iou_threshold=0.25).detections == 1
    assert best_f1_operating_point(shifted, gts, ("a", "b"), iou_threshold=0.5) is None


def test_no_ground_truth_or_no_true_positive_has_no_operating_point():
    assert best_f1_operating_point(PREDS, [scene([], [])], ("a",)) is None
    assert best_f1_operating_point([scene([], [], [])], GT, ("a",)) is None
    assert best_f1_operating_point([scene([box(40)], [0], [0.9])], GT, ("a",)) is None


def test_bad_input_names_the_scene():
    bad = [scene([box(0)], [0], [float("nan")])]
    with pytest.raises(EvaluationInputError, match=r"preds\[0\]\['scores'\]"):
        best_f1_operating_point(bad, GT, ("a",))
    with pytest.raises(EvaluationInputError, match="iou_thresholds"):
        best_f1_operating_point(PREDS, GT, ("a",), iou_threshold=1.5)

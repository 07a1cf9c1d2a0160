"""Benchmark of the SUN RGB-D detection evaluation (prints figures; asserts nothing).

Target: a synthetic validation set the size of SUN RGB-D's (5,050 scenes, 100 predictions and
~5 GT boxes each, 10 classes), evaluated at the paper's 15 IoU thresholds (0.25:0.95), in
<= 30 s on a 2-core CPU and >= 20x faster than a straightforward per-pair Python-loop
implementation of the same definition, both timed in this run.

    python scripts/bench_evaluation.py [--scenes 5050] [--naive-scenes 200] [--seed 0]

The naive reference (``naive_evaluate``, below) is VoteNet's ``eval_det_cls`` written out: Python
loops over classes, thresholds, detections and GT boxes, with a pure-Python rotated IoU
(Sutherland-Hodgman clipping, as VoteNet's ``polygon_clip``). It is timed in two variants:

* ``cached``: each pair's IoU computed once and reused for every threshold (MMDetection3D's
  structure) -- the stronger baseline, against which the speed-up target is checked;
* ``per threshold``: the IoU recomputed at every threshold, as VoteNet's ``eval_det`` (called
  once per threshold) does; estimated from the measured IoU and matching costs.

It runs on ``--naive-scenes`` scenes and is extrapolated linearly to the full set (its cost is
linear in the number of scenes: every loop is per scene or per detection); the printout says so.
The same functions serve the tests (tests/test_detection_eval.py) as an independent reference.
Also printed: rotated-IoU throughput (pairs/s) of :func:`mtc.geometry.box3d_iou`.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from mtc.data.classes import CLASS_NAMES, MEAN_SIZES
from mtc.evaluation.detection import MAP_IOU_THRESHOLDS, evaluate_detections
from mtc.geometry.iou import box3d_iou, box3d_iou_aligned

# ----------------------------------------------------------------------------------------------
# Naive reference: plain Python, one pair at a time.


def naive_corners_bev(box: Sequence[float]) -> list[tuple[float, float]]:
    """The 4 BEV corners of ``[x, y, z, dx, dy, dz, yaw]``, counter-clockwise (plain Python)."""
    x, y, _, dx, dy, _, yaw = (float(v) for v in box)
    cos, sin = math.cos(yaw), math.sin(yaw)
    corners = []
    for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        u, v = sx * dx / 2, sy * dy / 2
        corners.append((x + u * cos - v * sin, y + u * sin + v * cos))
    return corners


def naive_polygon_clip(subject: list[tuple[float, float]], clipper: list[tuple[float, float]]):
    """Sutherland-Hodgman clipping of ``subject`` by the convex CCW polygon ``clipper``.

    As VoteNet's ``polygon_clip``, but a vertex within 1e-12 m^2 (cross product) of a clip line
    counts as inside: with an exact ``>= 0`` a vertex *on* the line (collinear edges: boxes
    shifted along their heading) can test outside by rounding, and the "crossing" of two
    parallel lines that follows is a point far away -- VoteNet's version has that flaw.
    """
    def inside(p, a, b):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= -1e-12

    def crossing(p, q, a, b):
        dc = (a[0] - b[0], a[1] - b[1])
        dp = (p[0] - q[0], p[1] - q[1])
        n1 = a[0] * b[1] - a[1] * b[0]
        n2 = p[0] * q[1] - p[1] * q[0]
        n3 = 1.0 / (dc[0] * dp[1] - dc[1] * dp[0])
        return ((n1 * dp[0] - n2 * dc[0]) * n3, (n1 * dp[1] - n2 * dc[1]) * n3)

    output = list(subject)
    for i in range(len(clipper)):
        a, b = clipper[i - 1], clipper[i]
        points, output = output, []
        if not points:
            break
        previous = points[-1]
        for point in points:
            if inside(point, a, b):
                if not inside(previous, a, b):
                    output.append(crossing(previous, point, a, b))
                output.append(point)
            elif inside(previous, a, b):
                output.append(crossing(previous, point, a, b))
            previous = point
    return output


def naive_polygon_area(points) -> float:
    area = 0.0
    for i in range(len(points)):
        x0, y0 = points[i - 1]
        x1, y1 = points[i]
        area += x0 * y1 - x1 * y0
    return abs(area) / 2


def naive_box3d_iou(box_a: Sequence[float], box_b: Sequence[float]) -> float:
    """Rotated 3D IoU of one pair (BEV polygon clipping x z overlap), plain Python."""
    volume_a = float(box_a[3]) * float(box_a[4]) * float(box_a[5])
    volume_b = float(box_b[3]) * float(box_b[4]) * float(box_b[5])
    if volume_a <= 0 or volume_b <= 0:
        return 0.0
    bev = naive_polygon_area(naive_polygon_clip(naive_corners_bev(box_a), naive_corners_bev(box_b)))
    top = min(box_a[2] + box_a[5] / 2, box_b[2] + box_b[5] / 2)
    bottom = max(box_a[2] - box_a[5] / 2, box_b[2] - box_b[5] / 2)
    intersection = bev * max(0.0, top - bottom)
    return intersection / (volume_a + volume_b - intersection)


def naive_voc_ap(rec: list[float], prec: list[float]) -> float:
    """VoteNet's ``voc_ap(rec, prec, use_07_metric=False)`` with explicit loops."""
    mrec = [0.0] + list(rec) + [1.0]
    mpre = [0.0] + list(prec) + [0.0]
    for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    return sum((mrec[i + 1] - mrec[i]) * mpre[i + 1] for i in range(len(mrec) - 1) if mrec[i + 1] != mrec[i])


def _as_lists(scene: Mapping[str, Any], key: str) -> list:
    value = scene[key]
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.asarray(value).tolist()


def naive_eval_det_cls(pred: dict[int, list], gt: dict[int, list], thresholds: Sequence[float],
                       iou_per_threshold: bool = False) -> list[tuple[float, float]]:
    """VoteNet's ``eval_det_cls`` for one class at several thresholds: [(AP, final recall)].

    ``pred``: {scene: [(box, score), ...]}, ``gt``: {scene: [box, ...]}. Detections are ranked
    with a stable sort (ties in input order), as :func:`mtc.evaluation.evaluate_detections`.
    """
    npos = sum(len(boxes) for boxes in gt.values())
    detections = [(scene, box, score) for scene in sorted(pred) for box, score in pred[scene]]
    order = sorted(range(len(detections)), key=lambda d: -detections[d][2])
    cache: dict[int, list[float]] = {}

    def overlaps(d: int) -> list[float]:
        scene, box, _ = detections[d]
        if iou_per_threshold or d not in cache:
            cache[d] = [naive_box3d_iou(box, g) for g in gt.get(scene, [])]
        return cache[d]

    results = []
    for threshold in thresholds:
        taken = {scene: [False] * len(boxes) for scene, boxes in gt.items()}
        tp, fp = [], []
        for d in order:
            scene = detections[d][0]
            ovmax, jmax = -math.inf, -1
            for j, iou in enumerate(overlaps(d)):
                if iou > ovmax:
                    ovmax, jmax = iou, j
            if ovmax > threshold and not taken[scene][jmax]:
                taken[scene][jmax] = True
                tp.append(1.0)
                fp.append(0.0)
            else:
                tp.append(0.0)
                fp.append(1.0)
        tp_cum, fp_cum, rec, prec = 0.0, 0.0, [], []
        for t, f in zip(tp, fp):
            tp_cum += t
            fp_cum += f
            rec.append(tp_cum / npos)
            prec.append(tp_cum / max(tp_cum + fp_cum, np.finfo(np.float64).eps))
        results.append((naive_voc_ap(rec, prec), rec[-1] if rec else 0.0))
    return results


def naive_evaluate(preds: Sequence[Mapping[str, Any]], gts: Sequence[Mapping[str, Any]],
                   class_names: Sequence[str] = CLASS_NAMES,
                   iou_thresholds: Sequence[float] = MAP_IOU_THRESHOLDS,
                   iou_per_threshold: bool = False) -> dict[str, np.ndarray]:
    """The whole evaluation, naively: {"ap": (T, C), "recall": (T, C)}, NaN for classes without GT."""
    num_classes = len(class_names)
    ap = np.full((len(iou_thresholds), num_classes), np.nan)
    recall = np.full((len(iou_thresholds), num_classes), np.nan)
    for c in range(num_classes):
        pred_c: dict[int, list] = {}
        gt_c: dict[int, list] = {}
        for scene, (p, g) in enumerate(zip(preds, gts)):
            for box, score, label in zip(_as_lists(p, "boxes"), _as_lists(p, "scores"), _as_lists(p, "labels")):
                if int(label) == c:
                    pred_c.setdefault(scene, []).append((box, score))
            for box, label in zip(_as_lists(g, "boxes"), _as_lists(g, "labels")):
                if int(label) == c:
                    gt_c.setdefault(scene, []).append(box)
        if not gt_c:
            continue
        for row, (value, rec) in enumerate(naive_eval_det_cls(pred_c, gt_c, iou_thresholds, iou_per_threshold)):
            ap[row, c], recall[row, c] = value, rec
    return {"ap": ap, "recall": recall}


# ----------------------------------------------------------------------------------------------
# Synthetic validation set


def synthetic_set(num_scenes: int, predictions: int = 100, mean_gt: float = 5.0, num_classes: int = 10,
                  seed: int = 0) -> tuple[list[dict], list[dict]]:
    """Scenes like SUN RGB-D's validation set and a detector's output on them.

    GT: Poisson(``mean_gt``) boxes per scene (at least 1) of random classes with their mean
    sizes x U(0.7, 1.3), in a 6 x 6 m room. Predictions: for each GT, 1-4 noisy copies (centre
    jitter 0.1-0.3 m, sizes x 0.8-1.2, yaw +-0.3 rad, a wrong class 20% of the time), the rest
    random boxes; scores uniform, higher on average for the noisy copies.
    """
    rng = np.random.default_rng(seed)
    sizes = np.asarray(MEAN_SIZES[:num_classes]) if num_classes <= len(MEAN_SIZES) else np.ones((num_classes, 3))
    preds, gts = [], []
    for _ in range(num_scenes):
        m = max(1, rng.poisson(mean_gt))
        labels = rng.integers(0, num_classes, m)
        gt_boxes = np.concatenate([
            rng.uniform([-3, 1, 0.2], [3, 7, 1.2], (m, 3)),
            sizes[labels] * rng.uniform(0.7, 1.3, (m, 3)),
            rng.uniform(-np.pi, np.pi, (m, 1))], 1)
        copies = np.minimum(rng.integers(1, 5, m), predictions // m)
        source = np.repeat(np.arange(m), copies)
        noisy = gt_boxes[source].copy()
        noisy[:, :3] += rng.normal(0, rng.uniform(0.1, 0.3, (len(source), 1)), (len(source), 3))
        noisy[:, 3:6] *= rng.uniform(0.8, 1.2, (len(source), 3))
        noisy[:, 6] += rng.uniform(-0.3, 0.3, len(source))
        noisy_labels = np.where(rng.random(len(source)) < 0.2, rng.integers(0, num_classes, len(source)),
                                labels[source])
        rest = predictions - len(source)
        rest_labels = rng.integers(0, num_classes, rest)
        random_boxes = np.concatenate([
            rng.uniform([-3, 1, 0.2], [3, 7, 1.2], (rest, 3)),
            sizes[rest_labels] * rng.uniform(0.5, 1.5, (rest, 3)),
            rng.uniform(-np.pi, np.pi, (rest, 1))], 1)
        preds.append({
            "boxes": np.concatenate([noisy, random_boxes]).astype(np.float32),
            "scores": np.concatenate([rng.uniform(0.3, 1.0, len(source)),
                                      rng.uniform(0.0, 0.7, rest)]).astype(np.float32),
            "labels": np.concatenate([noisy_labels, rest_labels]).astype(np.int64)})
        gts.append({"boxes": gt_boxes.astype(np.float32), "labels": labels.astype(np.int64)})
    return preds, gts


# ----------------------------------------------------------------------------------------------


def timed(function) -> tuple[float, Any]:
    start = time.perf_counter()
    out = function()
    return time.perf_counter() - start, out


def iou_throughput(seed: int) -> None:
    """Rotated-IoU pairs/s, with 1 torch thread and with the default, float64 and float32."""
    rng = np.random.default_rng(seed)
    boxes = torch.from_numpy(np.concatenate([
        rng.uniform(-2, 2, (1000, 3)), rng.uniform(0.2, 2, (1000, 3)), rng.uniform(-np.pi, np.pi, (1000, 1))], 1))
    far = boxes.clone()
    far[:, 0] += 100  # every pair rejected by the circumcircle test
    near = boxes.clone()
    near[:, :3] *= 0.1  # paired boxes around one point: (almost) every pair needs clipping
    near_a, near_b = near.repeat(100, 1), near.roll(1, 0).repeat(100, 1)
    box3d_iou(boxes[:10], boxes[:10])
    default_threads = torch.get_num_threads()
    for threads in sorted({1, default_threads}):
        torch.set_num_threads(threads)
        for dtype in (torch.float64, torch.float32):
            name = str(dtype).replace("torch.", "")
            a = boxes.to(dtype)
            seconds = min(timed(lambda: box3d_iou(a, a))[0] for _ in range(3))
            far_seconds = min(timed(lambda: box3d_iou(a, far.to(dtype)))[0] for _ in range(3))
            overlapping = 100 * float((box3d_iou(a, a) > 0).double().mean())
            print(f"box3d_iou         {name:7} {threads} thread(s): {1e6 / seconds / 1e6:5.2f} M pairs/s "
                  f"(1000 x 1000 boxes in a 4 m cube, {overlapping:.0f}% overlapping); "
                  f"apart: {1e6 / far_seconds / 1e6:5.1f} M pairs/s")
            x, y = near_a.to(dtype), near_b.to(dtype)
            seconds = min(timed(lambda: box3d_iou_aligned(x, y))[0] for _ in range(3))
            overlapping = 100 * float((box3d_iou_aligned(x, y) > 0).double().mean())
            print(f"box3d_iou_aligned {name:7} {threads} thread(s): {x.shape[0] / seconds / 1e6:5.2f} M pairs/s "
                  f"({x.shape[0]} pairs, {overlapping:.0f}% overlapping: the clipping kernel's rate)")
    torch.set_num_threads(default_threads)
    pairs = [(boxes[i].tolist(), near[(i * 7 + 1) % 1000].tolist()) for i in range(1000)]
    seconds, _ = timed(lambda: [naive_box3d_iou(p, q) for p, q in pairs])
    print(f"naive_box3d_iou (pure Python, for scale): {len(pairs) / seconds / 1e6:5.3f} M pairs/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=5050)
    parser.add_argument("--naive-scenes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    thresholds = MAP_IOU_THRESHOLDS
    print(f"machine: {torch.get_num_threads()} torch threads; {len(thresholds)} IoU thresholds "
          f"{thresholds[0]:.2f}..{thresholds[-1]:.2f}")

    build, (preds, gts) = timed(lambda: synthetic_set(args.scenes, seed=args.seed))
    num_pred = sum(len(p["scores"]) for p in preds)
    num_gt = sum(len(g["labels"]) for g in gts)
    print(f"synthetic set: {args.scenes} scenes, {num_pred} predictions, {num_gt} GT boxes "
          f"(built in {build:.1f} s)")

    evaluate_detections(preds[:50], gts[:50])  # warm-up (imports, allocator)
    fast_times = []
    for _ in range(3):
        seconds, result = timed(lambda: evaluate_detections(preds, gts))
        fast_times.append(seconds)
    fast = min(fast_times)
    print(f"fast   evaluate_detections, full set:        min {fast:6.2f} s  (runs: "
          f"{', '.join(f'{t:.2f}' for t in fast_times)})   target <= 30 s: {'MET' if fast <= 30 else 'MISSED'}")
    print(f"       AP@0.25 {result.ap_at(0.25):.4f}  AP@0.50 {result.ap_at(0.5):.4f}  mAP {result.map:.4f}")

    n = min(args.naive_scenes, args.scenes)
    sub_preds, sub_gts = preds[:n], gts[:n]
    fast_sub, fast_sub_result = timed(lambda: evaluate_detections(sub_preds, sub_gts))
    naive_sub, naive_result = timed(lambda: naive_evaluate(sub_preds, sub_gts))
    agree = np.allclose(fast_sub_result.ap, naive_result["ap"], atol=1e-9, equal_nan=True)
    scale = args.scenes / n
    naive_full = naive_sub * scale
    # The per-threshold variant: time the IoUs alone once, and add (T - 1) more of them.
    pairs = [(b, g) for p, q in zip(sub_preds, sub_gts)
             for b, lb in zip(p["boxes"].tolist(), p["labels"].tolist())
             for g, lg in zip(q["boxes"].tolist(), q["labels"].tolist()) if lb == lg]
    iou_seconds, _ = timed(lambda: [naive_box3d_iou(b, g) for b, g in pairs])
    naive_per_threshold_full = (naive_sub + (len(thresholds) - 1) * iou_seconds) * scale
    print(f"naive  (IoU cached), {n} scenes:            {naive_sub:6.2f} s  (fast on the same subset "
          f"{fast_sub:.2f} s; APs agree to 1e-9: {agree})")
    print(f"naive  (IoU cached), extrapolated x{scale:.2f} to {args.scenes} scenes: {naive_full:7.1f} s")
    print(f"naive  (IoU per threshold, VoteNet), extrapolated: {naive_per_threshold_full:7.1f} s "
          f"(its {len(pairs)} pair IoUs took {iou_seconds:.2f} s per pass on the subset)")
    ratio = naive_full / fast
    print(f"speed-up vs naive (IoU cached):        {ratio:6.1f}x   "
          f"target >= 20x: {'MET' if ratio >= 20 else 'MISSED'}")
    print(f"speed-up vs naive (IoU per threshold): {naive_per_threshold_full / fast:6.1f}x")

    iou_throughput(args.seed)


if __name__ == "__main__":
    main()

"""torchmetrics wrappers (single process and a real 2-process gloo DDP run) and repeated evaluation."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mtc.evaluation import (DetectionAP, EvaluationInputError, SegmentationIoU, evaluate_detections,
                            evaluate_repeated, evaluate_segmentation, summarize_runs)
from tiny_runs import free_port

_spec = importlib.util.spec_from_file_location(
    "bench_evaluation", Path(__file__).resolve().parents[1] / "scripts" / "bench_evaluation.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

NUM_SCENES = 24


def detection_data(tied: bool = False):
    preds, gts = bench.synthetic_set(NUM_SCENES, predictions=30, seed=11)
    preds[3] = {"boxes": np.zeros((0, 7)), "scores": np.zeros(0), "labels": np.zeros(0, dtype=np.int64)}
    gts[5] = {"boxes": np.zeros((0, 7)), "labels": np.zeros(0, dtype=np.int64)}
    if tied:
        for pred in preds:
            pred["scores"] = np.round(pred["scores"] * 4) / 4   # five score values: ties across scenes
    return preds, gts


SCENE_IDS = [f"{100 + i:06d}" for i in range(NUM_SCENES)]   # the dataset's order is the ids' order


def segmentation_data():
    rng = np.random.default_rng(12)
    gt = rng.integers(0, 11, (NUM_SCENES, 6, 8))
    gt[rng.random(gt.shape) < 0.2] = 255
    logits = rng.normal(size=(NUM_SCENES, 11, 6, 8))
    return torch.from_numpy(logits), torch.from_numpy(gt)


def test_detection_metric_equals_the_function():
    preds, gts = detection_data()
    metric = DetectionAP()
    for start in range(0, NUM_SCENES, 5):  # uneven batches, numpy and torch mixed
        batch_p = preds[start:start + 5]
        if start % 2:
            batch_p = [{k: torch.from_numpy(v) for k, v in p.items()} for p in batch_p]
        metric.update(batch_p, gts[start:start + 5])
    out = metric.compute()
    expected = evaluate_detections(preds, gts).to_flat_dict()
    assert set(out) == set(expected)
    for key, value in expected.items():
        assert (math.isnan(value) and math.isnan(out[key].item())) or out[key].item() == value, key
    np.testing.assert_array_equal(metric.last_result.ap, evaluate_detections(preds, gts).ap)
    metric.reset()
    metric.update(preds[:4], gts[:4])
    assert metric.compute()["mAP"].item() == pytest.approx(evaluate_detections(preds[:4], gts[:4]).map)


def test_detection_metric_rejects_bad_batches_with_the_scene_position():
    preds, gts = detection_data()
    metric = DetectionAP()
    metric.update(preds[:4], gts[:4])
    bad = [dict(p) for p in preds[4:8]]
    bad[2]["labels"] = bad[2]["labels"] + 100
    message = r"scenes 4\.\.7 since reset.*preds\[2\]\['labels'\] out of range"
    with pytest.raises(EvaluationInputError, match=message):
        metric.update(bad, gts[4:8])
    with pytest.raises(EvaluationInputError, match="same scenes"):
        metric.update(preds[:2], gts[:3])


def test_segmentation_metric_equals_the_function():
    logits, gt = segmentation_data()
    metric = SegmentationIoU()
    metric.update(logits[:10], gt[:10])
    metric.update(logits[10:].argmax(1), gt[10:])   # label maps work too
    out = metric.compute()
    expected = evaluate_segmentation(list(logits.argmax(1)), list(gt))
    assert out["mIoU"].item() == pytest.approx(expected.miou, abs=0)
    assert out["mIoU_objects"].item() == pytest.approx(expected.miou_objects, abs=0)
    np.testing.assert_array_equal(metric.last_result.confusion, expected.confusion)
    with pytest.raises(ValueError, match="SegmentationIoU.update: pred labels"):
        metric.update(torch.full((1, 6, 8), 11), gt[:1])


# -- DDP ---------------------------------------------------------------------------------------

def test_detection_metric_takes_scene_ids_with_every_batch_or_none():
    preds, gts = detection_data()
    metric = DetectionAP()
    metric.update(preds[:2], gts[:2], SCENE_IDS[:2])
    metric.update(preds[2:4], gts[2:4])
    with pytest.raises(EvaluationInputError, match="scene ids were given for 2 of 4 scenes"):
        metric.compute()
    with pytest.raises(EvaluationInputError, match="scene_ids must be numbers"):
        DetectionAP().update(preds[:1], gts[:1], ["kitchen"])
    with pytest.raises(EvaluationInputError, match="must name each of the 2 scenes"):
        DetectionAP().update(preds[:2], gts[:2], SCENE_IDS[:1])


def ddp_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size)
    try:
        logits, gt = segmentation_data()
        for scenario in ("interleaved", "rank_one_idle", "interleaved_tied"):
            preds, gts = detection_data(tied=scenario.endswith("tied"))
            detection, segmentation = DetectionAP(), SegmentationIoU()
            if scenario.startswith("interleaved"):
                # Interleaved shards, in batches of 3: the gathered scene order is not 0..N-1.
                mine = list(range(rank, NUM_SCENES, world_size))
            else:
                # Rank 1 sees no scene at all: its empty states must still gather.
                mine = list(range(NUM_SCENES)) if rank == 0 else []
            for start in range(0, len(mine), 3):
                index = mine[start:start + 3]
                ids = None if scenario == "interleaved" else [SCENE_IDS[i] for i in index]
                detection.update([preds[i] for i in index], [gts[i] for i in index], ids)
                segmentation.update(logits[index], gt[index])
            result = {"detection": {k: v.item() for k, v in detection.compute().items()},
                      "segmentation": {k: v.item() for k, v in segmentation.compute().items()}}
            torch.save(result, Path(out_dir) / f"{scenario}_rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_sync_gives_the_single_process_result(tmp_path):
    mp.spawn(ddp_worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    preds, gts = detection_data()
    logits, gt = segmentation_data()
    expected_segmentation = evaluate_segmentation(list(logits.argmax(1)), list(gt)).to_flat_dict()
    tied_preds, _ = detection_data(tied=True)
    detection_by_scenario = {"interleaved": evaluate_detections(preds, gts).to_flat_dict(),
                             "interleaved_tied": evaluate_detections(tied_preds, gts).to_flat_dict()}
    detection_by_scenario["rank_one_idle"] = detection_by_scenario["interleaved"]
    # The guard: in the gathered order (rank 0's scenes, then rank 1's) the ties rank otherwise.
    gathered = [*range(0, NUM_SCENES, 2), *range(1, NUM_SCENES, 2)]
    in_gathered_order = evaluate_detections([tied_preds[i] for i in gathered], [gts[i] for i in gathered])
    assert in_gathered_order.map != detection_by_scenario["interleaved_tied"]["mAP"]
    for scenario in ("interleaved", "rank_one_idle", "interleaved_tied"):
        expected_detection = detection_by_scenario[scenario]
        for rank in range(2):
            result = torch.load(tmp_path / f"{scenario}_rank{rank}.pt")
            for expected, got in ((expected_detection, result["detection"]),
                                  (expected_segmentation, result["segmentation"])):
                assert set(got) == set(expected)
                for key, value in expected.items():
                    same = (math.isnan(value) and math.isnan(got[key])) or got[key] == value
                    assert same, (scenario, rank, key)


# -- repeated evaluation -----------------------------------------------------------------------

def test_evaluate_repeated_reports_mean_and_sample_std():
    seen = []

    def evaluate_once(seed: int):
        seen.append(seed)
        return {"mAP": 0.30 + 0.01 * seed, "AP@0.25": torch.tensor(0.6), "count": seed}

    result = evaluate_repeated(evaluate_once)
    assert seen == [0, 1, 2, 3, 4]
    assert result.mean["mAP"] == pytest.approx(0.32)
    assert result.std["mAP"] == pytest.approx(np.std([0.30, 0.31, 0.32, 0.33, 0.34], ddof=1))
    assert result.std["AP@0.25"] == pytest.approx(0.0, abs=1e-12)
    assert result.format("mAP") == "32.0 ± 1.6"
    assert result.to_dict()["runs"][2]["count"] == 2.0
    single = evaluate_repeated(evaluate_once, seeds=(7,))
    assert math.isnan(single.std["mAP"]) and single.format("mAP") == "37.0"
    assert summarize_runs([{"a": 1.0}, {"a": 3.0}], ddof=0).std["a"] == pytest.approx(1.0)


def test_evaluate_repeated_over_real_evaluations():
    def evaluate_once(seed: int):
        return evaluate_detections(*bench.synthetic_set(6, predictions=20, seed=seed)).to_flat_dict()

    result = evaluate_repeated(evaluate_once, seeds=(0, 1, 2))
    runs = [evaluate_once(s)["mAP"] for s in (0, 1, 2)]
    assert result.mean["mAP"] == pytest.approx(np.mean(runs))
    assert result.std["mAP"] == pytest.approx(np.std(runs, ddof=1))


def test_evaluate_repeated_rejects_bad_runs():
    with pytest.raises(ValueError, match="distinct"):
        evaluate_repeated(lambda s: {"a": 1.0}, seeds=(1, 1))
    with pytest.raises(ValueError, match="seed 1 reports different metrics.*missing \\['b'\\]"):
        evaluate_repeated(lambda s: {"a": 1.0, "b": 2.0} if s == 0 else {"a": 1.0}, seeds=(0, 1))
    with pytest.raises(ValueError, match="metric 'a' of the run with seed 0 must be a number"):
        evaluate_repeated(lambda s: {"a": "high"}, seeds=(0,))
    with pytest.raises(ValueError, match="must return a dict"):
        evaluate_repeated(lambda s: 0.5, seeds=(0,))

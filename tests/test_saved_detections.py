"""detections.npz: every 3D stage's boxes of an evaluation pass, written and read back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtc.data.classes import CLASS_NAMES
from mtc.evaluation import evaluate_detections
from mtc.evaluation.saved_detections import load_detections, save_detections


def random_scenes(generator: np.random.Generator, counts, with_scores: bool) -> list[dict]:
    scenes = []
    for count in counts:
        boxes = np.concatenate([generator.uniform(-3, 3, (count, 3)), generator.uniform(0.3, 2.0, (count, 3)),
                                generator.uniform(-np.pi, np.pi, (count, 1))], axis=1).astype(np.float32)
        scene = {"boxes": torch.from_numpy(boxes), "labels": torch.from_numpy(generator.integers(0, 10, count))}
        if with_scores:
            scene["scores"] = torch.from_numpy(generator.uniform(0, 1, count).astype(np.float32))
        scenes.append(scene)
    return scenes


@pytest.fixture
def evaluation_pass():
    """Three scenes, the second without any box of either stage, the last without ground truth."""
    generator = np.random.default_rng(0)
    ground_truth = random_scenes(generator, [4, 3, 0], with_scores=False)
    # The Proposer's boxes are the GT jittered (so that some match) plus clutter; the Refiner keeps fewer.
    proposer = random_scenes(generator, [30, 0, 5], with_scores=True)
    proposer[0]["boxes"][:4] = ground_truth[0]["boxes"] + 0.05
    proposer[0]["labels"][:4] = ground_truth[0]["labels"]
    refiner = random_scenes(generator, [8, 0, 2], with_scores=True)
    return ("000201", "000202", "000203"), {"proposer": proposer, "refiner": refiner}, ground_truth


def test_the_file_gives_back_every_box_and_the_same_ap(tmp_path, evaluation_pass):
    scene_ids, stages, ground_truth = evaluation_pass
    path = save_detections(tmp_path / "detections.npz", scene_ids, stages, ground_truth, CLASS_NAMES, seed=3)
    saved = load_detections(path)
    assert saved.scene_ids == scene_ids and saved.class_names == tuple(CLASS_NAMES)
    assert saved.seed == 3 and saved.split == "val" and list(saved.stages) == ["proposer", "refiner"]
    assert saved.final_stage == "refiner"
    for name, scenes in stages.items():
        for ours, theirs in zip(scenes, saved.stages[name], strict=True):
            for key in ("boxes", "scores", "labels"):
                assert np.array_equal(ours[key].numpy(), theirs[key])
    assert [len(scene["boxes"]) for scene in saved.ground_truth] == [4, 3, 0]
    for name in stages:
        expected = evaluate_detections(stages[name], ground_truth).to_flat_dict()
        again = saved.evaluate(name).to_flat_dict()
        assert again.keys() == expected.keys()
        assert all(again[k] == expected[k] or (np.isnan(again[k]) and np.isnan(expected[k])) for k in expected)
    assert saved.evaluate().to_flat_dict()["mAP"] == saved.evaluate("refiner").to_flat_dict()["mAP"]
    assert saved.evaluate("proposer", iou_thresholds=(0.25,)).ap_at(0.25) > 0  # the jittered GT matches
    with pytest.raises(KeyError, match="no stage 'painter'; it holds proposer, refiner"):
        saved.evaluate("painter")


def test_a_pass_without_any_box_round_trips(tmp_path):
    empty = {"boxes": torch.zeros(0, 7), "scores": torch.zeros(0), "labels": torch.zeros(0, dtype=torch.long)}
    gt = {"boxes": torch.zeros(0, 7), "labels": torch.zeros(0, dtype=torch.long)}
    saved = load_detections(save_detections(tmp_path / "d.npz", ["000001"], {"proposer": [empty]}, [gt],
                                            CLASS_NAMES))
    assert saved.seed is None and saved.stages["proposer"][0]["boxes"].shape == (0, 7)


def test_inconsistent_input_is_refused_before_anything_is_written(tmp_path, evaluation_pass):
    scene_ids, stages, ground_truth = evaluation_pass
    path = tmp_path / "detections.npz"
    with pytest.raises(ValueError, match="2 ground-truth scenes for 3 scene ids"):
        save_detections(path, scene_ids, stages, ground_truth[:2], CLASS_NAMES)
    with pytest.raises(ValueError, match="stage 'refiner' has 1 scenes for 3 scene ids"):
        save_detections(path, scene_ids, {**stages, "refiner": stages["refiner"][:1]}, ground_truth, CLASS_NAMES)
    with pytest.raises(ValueError, match="may not be named 'gt'"):
        save_detections(path, scene_ids, {"gt": stages["proposer"]}, ground_truth, CLASS_NAMES)
    assert list(tmp_path.iterdir()) == []


def test_files_that_are_not_detections_are_refused_by_name(tmp_path, evaluation_pass):
    scene_ids, stages, ground_truth = evaluation_pass
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match=f"{garbage}: not a readable detections.npz"):
        load_detections(garbage)
    other = tmp_path / "pr_curves.npz"
    np.savez(other, class_names=np.array(["bed"]))
    with pytest.raises(ValueError, match="pr_curves.npz: not a readable detections.npz .*format marker"):
        load_detections(other)
    good = save_detections(tmp_path / "detections.npz", scene_ids, stages, ground_truth, CLASS_NAMES)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated.npz: not a readable detections.npz"):
        load_detections(truncated)
    with pytest.raises(ValueError, match="missing.npz: not a readable detections.npz"):
        load_detections(tmp_path / "missing.npz")
    # Arrays edited out of step with each other: named, not an IndexError later.
    with np.load(good, allow_pickle=False) as data:
        arrays = dict(data)
    arrays["refiner/scores"] = arrays["refiner/scores"][:-1]
    np.savez(tmp_path / "edited.npz", **arrays)
    with pytest.raises(ValueError, match="arrays of 'refiner' disagree in shape"):
        load_detections(tmp_path / "edited.npz")

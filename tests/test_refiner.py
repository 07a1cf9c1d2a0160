"""The Refiner stage (paper §3.4, Eq. 4-6): RoI sampling, targets, 2D-to-3D fusion policies, loss, detections."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.data.classes import NUM_CLASSES, NUM_SEG_CLASSES
from mtc.geometry import box3d_iou_aligned, enlarge_boxes, geometric_features, limit_period, points_in_boxes
from mtc.models.cascade import CascadeModule
from mtc.models.detector import HEADLINE_METRICS
from mtc.models.refiner import RAW, Refiner
from mtc.models.refiner_network import RefinerPointNet
from mtc.models.painting import bilinear_pixel_values
from mtc.models.refiner_points import sample_roi_points
from mtc.models.refiner_targets import decode_residuals, encode_residuals, iou_target, refiner_targets
from mtc.models.stage import RECURSION_PASS, evaluation_generator
from test_segmentation_stages import HEIGHT, WIDTH, camera_batch, proposer, seg3dto2d

pytestmark = pytest.mark.usefixtures("single_torch_thread")

CONF = Path(__file__).resolve().parents[1] / "conf" / "refiner"
SEG = "seg3dto2d"


def tiny_network(in_channels: int = 9) -> RefinerPointNet:
    return RefinerPointNet(in_channels, point_mlp=(16, 16, 32), fc=(32, 32), head_channels=32)


def refiner(segmentation_stage: str | None = None, fusion_train: str = "aux", fusion_test: str = "dl3+aux",
            **kwargs) -> Refiner:
    channels = 9
    if segmentation_stage is not None:
        channels += 128 if fusion_train == "dl3_features" else NUM_SEG_CLASSES
    kwargs = {"points_per_roi": 32, "eval_points_per_roi": 48, **kwargs}
    return Refiner(tiny_network(channels), segmentation_stage=segmentation_stage, fusion_train=fusion_train,
                   fusion_test=fusion_test, **kwargs)


def with_proposals(batch: dict, copies: int = 3, seed: int = 1) -> dict:
    """Proposals: the GT boxes jittered ``copies`` times, random class distributions and objectness."""
    generator = torch.Generator().manual_seed(seed)
    gt = batch["gt_boxes"]
    boxes = gt.repeat(1, copies, 1) + 0.05 * torch.randn(gt.shape[0], gt.shape[1] * copies, 7, generator=generator)
    boxes[..., 3:6] = boxes[..., 3:6].abs() + 0.2
    b, k = boxes.shape[:2]
    probs = torch.rand(b, k, NUM_CLASSES, generator=generator).softmax(-1)
    return {**batch, "proposal_boxes": boxes, "proposal_class_probs": probs,
            "proposal_objectness": torch.rand(b, k, generator=generator)}


def with_segmentation(batch: dict, seed: int = 2) -> dict:
    """The keys a 2D stage named seg3dto2d adds: random logits of both heads and stride-4 DL3 features."""
    generator = torch.Generator().manual_seed(seed)
    b = batch["image"].shape[0]
    return {**batch, f"{SEG}_dl3_logits": torch.randn(b, NUM_SEG_CLASSES, HEIGHT, WIDTH, generator=generator),
            f"{SEG}_aux_logits": torch.randn(b, NUM_SEG_CLASSES, HEIGHT, WIDTH, generator=generator),
            f"{SEG}_dl3_features": torch.randn(b, 128, HEIGHT // 4, WIDTH // 4, generator=generator)}


def same_boxes(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-6) -> None:
    """Equal as boxes: same centre and sizes, yaw equal modulo pi (a box turned by pi is the same box)."""
    torch.testing.assert_close(a[..., :6], b[..., :6], atol=atol, rtol=0)
    yaw_difference = limit_period(a[..., 6] - b[..., 6], 0.5, math.pi)
    torch.testing.assert_close(yaw_difference, torch.zeros_like(yaw_difference), atol=atol, rtol=0)


# ------------------------------------------------------------------------------------------
# Sampling points per RoI
# ------------------------------------------------------------------------------------------

@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), num_points=st.integers(0, 60), num_boxes=st.integers(1, 5),
       num_samples=st.integers(1, 24))
def test_sampling_draws_inside_without_replacement_when_it_can(seed, num_points, num_boxes, num_samples):
    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(2, num_points, 3, generator=generator, dtype=torch.float64) * 4 - 2
    boxes = torch.cat([torch.rand(2, num_boxes, 3, generator=generator, dtype=torch.float64) * 4 - 2,
                       torch.rand(2, num_boxes, 3, generator=generator, dtype=torch.float64) * 2 + 0.05,
                       torch.rand(2, num_boxes, 1, generator=generator, dtype=torch.float64) * 6 - 3], -1)
    sample = sample_roi_points(points, boxes, num_samples, torch.Generator().manual_seed(seed))
    assert sample.index.shape == (2, num_boxes, num_samples) and sample.count.shape == (2, num_boxes)
    for b in range(2):
        inside = points_in_boxes(points[b], boxes[b])  # (N, K), the reference containment
        for k in range(num_boxes):
            members = set(inside[:, k].nonzero()[:, 0].tolist())
            drawn = sample.index[b, k].tolist()
            assert sample.count[b, k] == len(members)
            if not members:
                continue  # an empty RoI: indices are meaningless, count says so
            assert set(drawn) <= members
            if len(members) >= num_samples:
                assert len(set(drawn)) == num_samples  # without replacement
            else:
                assert set(drawn) == members  # every inside point, the rest drawn with replacement
    again = sample_roi_points(points, boxes, num_samples, torch.Generator().manual_seed(seed))
    assert torch.equal(again.index, sample.index)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_cpu_sampling_kernel_equals_the_sort_of_the_inside_pairs(seed, monkeypatch):
    """Old vs new: the compiled per-box pass (CPU) against the sort of all (scene, box, priority) keys
    (the implementation before it, still the path of every other device): the same indices and counts."""
    import mtc.models.refiner_points as refiner_points

    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(3, 2000, 3, generator=generator) * torch.tensor([6.0, 6.0, 2.0]) - torch.tensor([3.0, 0.0, 1.0])
    boxes = torch.cat([points[:, :40] + 0.1 * torch.randn(3, 40, 3, generator=generator),
                       torch.rand(3, 40, 3, generator=generator) * 1.2 + 0.1,
                       torch.rand(3, 40, 1, generator=generator) * 6 - 3], -1)
    boxes[1, 5, :3] = 50.0  # an empty box
    new = sample_roi_points(points, boxes, 16, torch.Generator().manual_seed(seed))
    monkeypatch.setattr(refiner_points, "_ranked_inside_cpu", refiner_points._ranked_inside)
    old = sample_roi_points(points, boxes, 16, torch.Generator().manual_seed(seed))
    assert torch.equal(new.count, old.count) and torch.equal(new.index, old.index)
    assert new.count[1, 5] == 0 and (new.count < 16).any() and (new.count > 16).any()  # every case occurs


def test_sampling_on_the_thread_pool_under_inference_mode_as_validation_runs_it():
    # Two threads, so that the scenes really go to the ops pool, whose threads do not inherit
    # inference mode (Lightning validates under torch.inference_mode).
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(3, 500, 3, generator=generator) * 4 - 2
    boxes = torch.cat([points[:, :6], torch.full((3, 6, 3), 1.0), torch.zeros(3, 6, 1)], -1)
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        expected = sample_roi_points(points, boxes, 16, torch.Generator().manual_seed(1))
        with torch.inference_mode():
            got = sample_roi_points(points, boxes, 16, torch.Generator().manual_seed(1))
    finally:
        torch.set_num_threads(previous)
    assert torch.equal(expected.index, got.index) and torch.equal(expected.count, got.count)
    assert (expected.count > 0).all()


def test_replacement_draws_are_spread_over_the_inside_points():
    points = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [5.0, 5.0, 5.0]]])
    box = torch.tensor([[[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    sample = sample_roi_points(points, box, 3000, torch.Generator().manual_seed(0))
    counts = torch.bincount(sample.index.flatten(), minlength=4)
    assert counts[3] == 0 and (counts[:3] > 800).all()  # ~1000 each: uniform with replacement


def test_points_drawn_lie_in_the_enlarged_box_and_features_are_the_geometric_features():
    stage = refiner(enlarge_ratio=1.5, enlarge_margin=0.1).train()
    batch = with_proposals(camera_batch())
    rois = stage.roi_features(batch, torch.Generator().manual_seed(3))
    proposals = batch["proposal_boxes"]
    enlarged = enlarge_boxes(proposals, 1.5, 0.1)
    xyz = batch["points"][..., :3]
    assert rois.features.shape == (2, proposals.shape[1], 32, 9) and rois.valid.all()
    some_outside_the_proposal = False
    for b in range(2):
        for k in range(proposals.shape[1]):
            drawn = xyz[b, rois.point_index[b, k]]
            assert points_in_boxes(drawn, enlarged[b, k][None]).all()
            some_outside_the_proposal |= bool((~points_in_boxes(drawn, proposals[b, k][None])).any())
            # Features w.r.t. the un-enlarged proposal, exactly geometric_features of the drawn points.
            expected = geometric_features(drawn[None], proposals[b, k][None])[0]
            torch.testing.assert_close(rois.features[b, k], expected, rtol=0, atol=0)
    assert some_outside_the_proposal  # the enlargement adds context points (negative face distances)
    for b in range(2):
        assert rois.point_count[b].tolist() == points_in_boxes(xyz[b], enlarged[b]).sum(0).tolist()


def test_an_empty_proposal_gets_zero_features_and_keeps_its_box():
    stage = refiner().train()
    batch = with_proposals(camera_batch())
    batch["proposal_boxes"][0, 1] = torch.tensor([40.0, 40.0, 40.0, 0.5, 0.5, 0.5, 0.3])  # far from every point
    out = stage(batch)
    valid = out[RAW]["roi_valid"]
    assert not valid[0, 1] and valid.sum() == valid.numel() - 1
    assert not stage.roi_features(batch).features[0, 1].any()
    torch.testing.assert_close(out["refined_boxes"][0, 1], batch["proposal_boxes"][0, 1], rtol=0, atol=0)
    torch.testing.assert_close(out["refined_class_probs"][0, 1], batch["proposal_class_probs"][0, 1], rtol=0, atol=0)
    assert out["refined_iou"][0, 1] == 0 and out["refined_confidence"][0, 1] == 0
    losses = stage.compute_loss({**batch, **out})
    assert all(torch.isfinite(v) for v in losses.values())


def test_every_proposal_empty_gives_a_zero_loss_with_gradients():
    stage = refiner().train()
    batch = with_proposals(camera_batch())
    batch["proposal_boxes"][..., :3] += 50.0
    out = stage(batch)
    losses = stage.compute_loss({**batch, **out})
    assert float(losses["loss"].detach()) == 0.0
    losses["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in stage.network.parameters())


# ------------------------------------------------------------------------------------------
# Targets: residual coding, matching, Eq. 6
# ------------------------------------------------------------------------------------------

box_values = st.tuples(*[st.floats(-5, 5)] * 3, *[st.floats(0.05, 5)] * 3, st.floats(-math.pi, math.pi))


@settings(max_examples=200, deadline=None)
@given(gt=box_values, proposal=box_values)
def test_decode_inverts_encode(gt, proposal):
    gt, proposal = torch.tensor(gt, dtype=torch.float64), torch.tensor(proposal, dtype=torch.float64)
    residuals = encode_residuals(gt, proposal)
    assert -math.pi / 2 <= residuals[6] < math.pi / 2  # heading modulo pi: the nearer equivalent heading
    decoded = decode_residuals(residuals, proposal)
    same_boxes(decoded, gt, atol=1e-9)
    assert float(box3d_iou_aligned(decoded, gt)) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(proposal=box_values, centre=st.tuples(*[st.floats(-2, 2)] * 3), sizes=st.tuples(*[st.floats(-3, 3)] * 3),
       heading=st.floats(-1.5, 1.5))
def test_encode_inverts_decode(proposal, centre, sizes, heading):
    proposal = torch.tensor(proposal, dtype=torch.float64)
    residuals = torch.tensor([*centre, *sizes, heading], dtype=torch.float64)
    torch.testing.assert_close(encode_residuals(decode_residuals(residuals, proposal), proposal), residuals,
                               atol=1e-9, rtol=0)


def test_residuals_of_an_analytic_case():
    proposal = torch.tensor([1.0, 2.0, 0.5, 2.0, 1.0, 0.5, math.pi / 2])  # heading along +y
    gt = torch.tensor([1.0, 3.0, 0.75, 4.0, 1.0, 0.25, math.pi / 2 + 0.1 + math.pi])  # 1 m ahead, turned by pi + 0.1
    expected = torch.tensor([0.5, 0.0, 0.5, math.log(2.0), 0.0, math.log(0.5), 0.1])
    torch.testing.assert_close(encode_residuals(gt, proposal), expected, atol=1e-6, rtol=0)


def test_matching_by_3d_iou_on_a_constructed_case():
    gt = torch.tensor([[[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0], [5.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.3],
                        [10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]],
                       [[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0], [0.0] * 7, [0.0] * 7]])
    labels = torch.tensor([[4, 7, 1], [2, -1, -1]])
    valid = torch.tensor([[True, True, False], [False, False, False]])  # scene 1 has no (valid) GT
    proposals = torch.tensor([[0.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0],  # = GT 0: IoU 1
                              [1.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0],  # half of GT 0: IoU 1/3
                              [1.5, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0],  # a quarter: IoU 1/7
                              [10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0],  # on the padding box only: IoU 0
                              [5.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.3 - math.pi]])  # GT 1 turned by pi: IoU 1
    targets = refiner_targets(proposals[None].repeat(2, 1, 1), gt, labels, valid, NUM_CLASSES, positive_iou=0.25)
    torch.testing.assert_close(targets.matched_iou[0], torch.tensor([1.0, 1 / 3, 1 / 7, 0.0, 1.0]), atol=1e-5, rtol=0)
    assert targets.matched_index[0, [0, 1, 2, 4]].tolist() == [0, 0, 0, 1]
    assert targets.positive[0].tolist() == [True, True, False, False, True]
    assert targets.class_target[0].tolist() == [4, 4, NUM_CLASSES, NUM_CLASSES, 7]  # background = C
    residuals = targets.residual_target[0]
    torch.testing.assert_close(residuals[1], torch.tensor([-0.5, 0, 0, 0, 0, 0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(residuals[[0, 2, 3, 4]], torch.zeros(4, 7), atol=1e-6, rtol=0)  # pi turn: 0
    torch.testing.assert_close(targets.iou_target[0], iou_target(targets.matched_iou[0]), rtol=0, atol=0)
    # Scene 1: no GT, every proposal a background negative with IoU target 0.
    assert not targets.positive[1].any() and (targets.class_target[1] == NUM_CLASSES).all()
    assert not targets.iou_target[1].any() and not targets.residual_target[1].any()


def test_iou_targets_are_eq6():
    iou = torch.tensor([0.0, 0.1, 0.15, 0.4, 0.5, 0.65, 0.8, 1.0])
    torch.testing.assert_close(iou_target(iou), torch.tensor([0.0, 0.0, 0.0, 0.5, 0.7, 1.0, 1.0, 1.0]),
                               atol=1e-6, rtol=0)


def test_the_perfect_residuals_decode_to_the_gt_and_cost_no_box_loss():
    stage = refiner().train()
    batch = with_proposals(camera_batch())
    out = stage(batch)
    targets = refiner_targets(batch["proposal_boxes"], batch["gt_boxes"], batch["gt_labels"], batch["gt_valid"],
                              NUM_CLASSES, stage.positive_iou)
    assert targets.positive.all()  # the jittered copies overlap their GT well
    matched = torch.gather(batch["gt_boxes"], 1, targets.matched_index[..., None].expand(-1, -1, 7))
    same_boxes(decode_residuals(targets.residual_target, batch["proposal_boxes"]), matched, atol=1e-5)
    perfect = {**out, RAW: {**out[RAW], "residuals": targets.residual_target}}
    assert float(stage.compute_loss({**batch, **perfect})["loss_box"].detach()) == pytest.approx(0.0, abs=1e-12)
    assert float(stage.compute_loss({**batch, **out})["loss_box"].detach()) > 0


# ------------------------------------------------------------------------------------------
# The stage: shapes, loss, gradients, training, detections, determinism
# ------------------------------------------------------------------------------------------

def test_outputs_have_the_documented_shapes_and_ranges():
    stage = refiner().train()
    batch = with_proposals(camera_batch())
    out = stage(batch)
    b, k = batch["proposal_boxes"].shape[:2]
    assert out["refined_boxes"].shape == (b, k, 7) and out["refined_class_probs"].shape == (b, k, NUM_CLASSES)
    assert out["refined_iou"].shape == (b, k) and out["refined_confidence"].shape == (b, k)
    assert out[RAW]["class_logits"].shape == (b, k, NUM_CLASSES + 1) and out[RAW]["residuals"].shape == (b, k, 7)
    torch.testing.assert_close(out["refined_class_probs"].sum(-1), torch.ones(b, k))
    for key in ("refined_iou", "refined_confidence"):
        assert ((out[key] >= 0) & (out[key] <= 1)).all()
    assert (out["refined_boxes"][..., 3:6] > 0).all()
    # The default score_mode, objectness_iou: the Proposer's objectness x the IoU estimate.
    torch.testing.assert_close(out["refined_confidence"], batch["proposal_objectness"] * out["refined_iou"])
    # class_iou: P(foreground) x IoU estimate.
    class_iou = refiner(score_mode="class_iou").train()
    class_iou.load_state_dict(stage.state_dict())
    torch.manual_seed(0)
    out = stage(batch)
    torch.manual_seed(0)
    with_class = class_iou(batch)
    foreground = 1 - with_class[RAW]["class_logits"].softmax(-1)[..., -1]
    torch.testing.assert_close(with_class["refined_confidence"], foreground * with_class["refined_iou"])
    stage.eval()
    assert stage.roi_features(batch).features.shape[2] == 48  # eval_points_per_roi


def test_class_source_labels_the_refined_boxes_with_either_head_or_both():
    stage = refiner().eval()
    batch = with_proposals(camera_batch())
    own = stage(batch)
    proposal = batch["proposal_class_probs"]
    by_head = own[RAW]["class_logits"][..., :-1].softmax(-1)
    valid = own[RAW]["roi_valid"]
    assert valid.any()
    torch.testing.assert_close(own["refined_class_probs"][valid], by_head[valid])  # the default: the Refiner's head
    outputs = {}
    for source in ("proposer", "product"):
        other = refiner(class_source=source).eval()
        other.load_state_dict(stage.state_dict())
        outputs[source] = other(batch)
        # Only the labels change: boxes, IoU and confidence are the default's, bit for bit.
        for key in ("refined_boxes", "refined_iou", "refined_confidence"):
            torch.testing.assert_close(outputs[source][key], own[key], rtol=0, atol=0)
    torch.testing.assert_close(outputs["proposer"]["refined_class_probs"], proposal)
    product = by_head * proposal
    torch.testing.assert_close(outputs["product"]["refined_class_probs"][valid],
                               (product / product.sum(-1, keepdim=True))[valid])
    assert not torch.allclose(outputs["product"]["refined_class_probs"][valid], by_head[valid])
    with pytest.raises(ValueError, match="class_source must be one of"):
        refiner(class_source="vote")


def test_loss_is_finite_and_the_box_term_vanishes_without_gt():
    stage = refiner().train()
    batch = with_proposals(camera_batch())
    losses = stage.compute_loss({**batch, **stage(batch)})
    assert set(losses) >= {"loss", "loss_box", "loss_cls", "loss_iou"}
    torch.testing.assert_close(losses["loss"], losses["loss_box"] + losses["loss_cls"] + losses["loss_iou"])
    no_gt = {**batch, "gt_valid": torch.zeros_like(batch["gt_valid"]),
             "gt_labels": torch.full_like(batch["gt_labels"], -1)}
    out = stage(no_gt)
    losses = stage.compute_loss({**no_gt, **out})
    assert float(losses["loss_box"].detach()) == 0.0 and all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in stage.network.parameters() if p.grad is not None)
    # Empty GT tensors (M = 0) work too.
    empty = {**batch, "gt_boxes": torch.zeros(2, 0, 7), "gt_labels": torch.zeros(2, 0, dtype=torch.long),
             "gt_valid": torch.zeros(2, 0, dtype=torch.bool)}
    losses = stage.compute_loss({**empty, **stage(empty)})
    assert float(losses["loss_box"].detach()) == 0.0 and torch.isfinite(losses["loss"])


def test_the_fusion_and_the_refiner_draw_their_evaluation_points_independently(monkeypatch):
    """Both begin with sampling_priorities of the scene's N points. Seeded alike (eval_sampling_seed
    0 each), they drew the same permutation, so the Refiner's RoI points were the very points the
    fusion map had written for each proposal, a coupling training's one global stream never has."""
    import mtc.models.fusion as fusion_module
    import mtc.models.refiner_points as refiner_points_module

    drawn: dict[str, list[torch.Tensor]] = {"fusion": [], "refiner": []}

    def recording(name, draw):
        def recorded(*args, **kwargs):
            drawn[name].append(draw(*args, **kwargs))
            return drawn[name][-1]
        return recorded

    monkeypatch.setattr(fusion_module, "sampling_priorities", recording("fusion", fusion_module.sampling_priorities))
    monkeypatch.setattr(refiner_points_module, "sampling_priorities",
                        recording("refiner", refiner_points_module.sampling_priorities))
    torch.manual_seed(5)
    stages = {"proposer": proposer(), "seg3dto2d": seg3dto2d(), "refiner": refiner(SEG)}
    assert stages["seg3dto2d"].eval_sampling_seed == stages["refiner"].eval_sampling_seed == 0
    cascade = CascadeModule(stages).eval()
    batch = camera_batch()
    with torch.no_grad():
        cascade(batch)
        cascade(batch)
    fusion, roi = drawn["fusion"], drawn["refiner"]
    assert len(fusion) == len(roi) == 2  # one draw each per forward pass
    assert torch.equal(fusion[0], fusion[1]) and torch.equal(roi[0], roi[1])  # an evaluation is reproducible
    assert fusion[0].shape == roi[0].shape and not torch.equal(fusion[0], roi[0])
    # A recursive pass (cascade_pass k) draws afresh, as the same seed alone would not.
    with torch.no_grad():
        cascade.run_stages({**batch, RECURSION_PASS: 1})
    assert not torch.equal(fusion[2], fusion[0]) and not torch.equal(roi[2], roi[0])
    draws = [torch.randperm(50, generator=evaluation_generator(0, "refiner", {RECURSION_PASS: k})) for k in (0, 0, 1)]
    assert torch.equal(draws[0], draws[1]) and not torch.equal(draws[0], draws[2])


def test_a_batch_without_any_gt_box_trains_and_validates_the_whole_3d2d3d_cascade():
    """M = 0 (no scene of the batch holds one of the 10 classes: collate pads to no box at all)
    through every stage's loss, the backward pass and every stage's validation metrics."""
    torch.manual_seed(5)
    cascade = CascadeModule({"proposer": proposer(), "seg3dto2d": seg3dto2d(), "refiner": refiner(SEG)})
    batch = camera_batch()
    batch.update(gt_boxes=batch["gt_boxes"][:, :0], gt_labels=batch["gt_labels"][:, :0],
                 gt_valid=batch["gt_valid"][:, :0])
    losses = cascade.compute_losses(cascade.train()(batch))
    assert set(losses) == {"proposer", "seg3dto2d", "refiner"}
    assert all(torch.isfinite(value).all() for stage in losses.values() for value in stage.values())
    assert float(losses["proposer"]["box"].detach()) == 0.0 and float(losses["refiner"]["loss_box"].detach()) == 0.0
    sum(stage["loss"] for stage in losses.values()).backward()
    grads = [p.grad for p in cascade.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    with torch.no_grad():
        outputs = cascade.eval()(batch)
    for stage in cascade.stages.values():
        stage.update_metrics(outputs, "val")
    metrics = {name: stage.compute_metrics("val") for name, stage in cascade.stages.items()}
    assert metrics["seg3dto2d"] and all(math.isfinite(v) for v in metrics["seg3dto2d"].values())
    assert len(cascade.detections(outputs)) == 2  # detections without GT: false positives, no crash


def test_the_refiner_loss_trains_the_proposer_through_the_geometric_features():
    torch.manual_seed(0)
    cascade = CascadeModule({"proposer": proposer(), "refiner": refiner()})
    outputs = cascade(camera_batch())
    assert outputs[RAW]["roi_valid"].any()
    cascade.stages["refiner"].compute_loss(outputs)["loss"].backward()  # the refiner's loss alone
    reached = [name for name, p in cascade.stages["proposer"].named_parameters()
               if p.grad is not None and p.grad.abs().sum() > 0]
    assert any("proposal_head" in name for name in reached), "no gradient reached the proposal head"
    assert any("backbone" in name for name in reached), "no gradient reached the point backbone"
    # Control: with the proposals cut from the graph, nothing reaches the Proposer.
    cascade.zero_grad(set_to_none=True)
    outputs = cascade.stages["proposer"].run(camera_batch())
    outputs["proposal_boxes"] = outputs["proposal_boxes"].detach()
    stage = cascade.stages["refiner"]
    stage.compute_loss({**outputs, **stage(outputs)})["loss"].backward()
    assert all(p.grad is None for p in cascade.stages["proposer"].parameters())
    with torch.no_grad():  # the cascade's detections are the refiner's, not the proposer's
        outputs = cascade.eval()(camera_batch())
    detections, refined = cascade.detections(outputs), cascade.stages["refiner"].detections(outputs)
    proposed = cascade.stages["proposer"].detections(outputs)
    assert len(detections) == len(refined) == 2
    for ours, theirs in zip(detections, refined):
        assert ours.keys() == theirs.keys() and all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert any(not torch.equal(ours["boxes"], other["boxes"]) for ours, other in zip(detections, proposed))


def test_a_few_steps_on_a_fixed_batch_lower_the_loss():
    torch.manual_seed(0)
    stage = refiner().train()
    batch = with_proposals(camera_batch(), copies=4)
    optimizer = torch.optim.Adam(stage.parameters(), lr=3e-3)
    history = []
    for _ in range(40):
        losses = stage.compute_loss({**batch, **stage(batch)})
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        history.append(float(losses["loss"].detach()))
    assert np.mean(history[-5:]) < 0.5 * np.mean(history[:5]), history


def test_detections_are_valid_per_scene_dicts_and_feed_the_ap():
    stage = refiner().eval()
    batch = with_proposals(camera_batch())
    outputs = {**batch, **stage(batch)}
    detections = stage.detections(outputs)
    assert len(detections) == 2
    for scene in detections:
        assert set(scene) == {"boxes", "scores", "labels"}
        d = len(scene["scores"])
        assert d > 0 and scene["boxes"].shape == (d, 7) and scene["labels"].shape == (d,)
        assert torch.isfinite(scene["boxes"]).all() and ((scene["scores"] >= 0) & (scene["scores"] <= 1)).all()
        assert ((scene["labels"] >= 0) & (scene["labels"] < NUM_CLASSES)).all()
    stage.update_metrics(outputs, "train")
    assert stage.compute_metrics("train") == {}
    stage.update_metrics(outputs, "val")
    metrics = stage.compute_metrics("val")
    assert set(metrics) == set(HEADLINE_METRICS) and all(0 <= v <= 1 for v in metrics.values())
    assert stage.compute_metrics("val") == {}  # reset


def test_evaluation_is_deterministic():
    stage = refiner(SEG, fusion_test="dl3+aux").eval()
    batch = with_segmentation(with_proposals(camera_batch()))
    first, second = stage(batch), stage(batch)
    for key in ("refined_boxes", "refined_class_probs", "refined_iou", "refined_confidence"):
        assert torch.equal(first[key], second[key]), key


@pytest.mark.parametrize("input_norm, normalised", [(True, 20), ("geometric", 9), (False, 0)])
def test_input_norm_covers_all_the_geometric_or_none_of_the_features(input_norm, normalised):
    torch.manual_seed(0)
    network = RefinerPointNet(20, point_mlp=(16, 16, 32), fc=(32, 32), head_channels=32, input_norm=input_norm)
    seen = {}
    network.point_mlp.register_forward_pre_hook(lambda module, args: seen.update(x=args[0]))
    features = torch.randn(6, 40, 20) * 3 + 5  # far from zero mean and unit variance
    network.train()(features)
    x, raw = seen["x"], features.transpose(1, 2)
    mean, std = x.mean((0, 2)), x.std((0, 2), unbiased=False)
    # BatchNorm (affine at its initial identity) in training: each covered channel at mean 0, std 1.
    torch.testing.assert_close(mean[:normalised], torch.zeros(normalised), atol=1e-4, rtol=0)
    torch.testing.assert_close(std[:normalised], torch.ones(normalised), atol=1e-3, rtol=0)
    torch.testing.assert_close(x[:, normalised:], raw[:, normalised:], atol=0, rtol=0)  # the rest raw
    norms = [m for m in network.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert (norms[0].num_features == normalised) if normalised else norms[0].num_features == 16
    if input_norm is True:  # the default keeps its weights' names and shapes (checkpoints load)
        assert network.state_dict()["input_norm.running_mean"].shape == (20,)


def test_input_norm_refuses_other_values():
    with pytest.raises(ValueError, match="input_norm must be true, false or 'geometric', got 'fused'"):
        RefinerPointNet(20, input_norm="fused")
    with pytest.raises(ValueError, match="normalises the 9 geometric features, but in_channels=4"):
        RefinerPointNet(4, input_norm="geometric")


def test_evaluation_runs_the_pointnet_in_chunks_that_give_what_one_call_gives():
    whole = refiner(SEG).eval()
    chunked = refiner(SEG, eval_chunk_points=48 * 5).eval()  # 5 RoIs of 48 points a chunk
    chunked.load_state_dict(whole.state_dict())
    calls = []
    chunked.network.register_forward_hook(lambda module, inputs, output: calls.append(inputs[0].shape[0]))
    batch = with_segmentation(with_proposals(camera_batch()))
    expected, out = whole(batch), chunked(batch)
    valid = int(out[RAW]["roi_valid"].sum())
    assert valid > 10 and max(calls) == 5 and sum(calls) == valid and len(calls) == -(-valid // 5)
    for key in ("refined_boxes", "refined_class_probs", "refined_iou", "refined_confidence"):
        torch.testing.assert_close(out[key], expected[key], rtol=1e-6, atol=1e-6)
    # Training normalises over every RoI of the batch: one call, whatever the chunk size.
    calls.clear()
    chunked.train()(batch)
    assert calls == [valid]


def test_a_fused_refiner_takes_a_batch_without_proposals():
    batch = with_segmentation(with_proposals(camera_batch()))
    empty = {**batch, "proposal_boxes": batch["proposal_boxes"][:, :0],
             "proposal_class_probs": batch["proposal_class_probs"][:, :0],
             "proposal_objectness": batch["proposal_objectness"][:, :0]}
    for stage in (refiner(SEG).eval(), refiner().eval()):  # the fused one raised in view(..., -1)
        out = stage(empty)
        assert out["refined_boxes"].shape == (batch["image"].shape[0], 0, 7)
        scenes = stage.detections({**empty, **out})
        assert len(scenes) == batch["image"].shape[0] and all(len(scene["boxes"]) == 0 for scene in scenes)


# ------------------------------------------------------------------------------------------
# 2D-to-3D fusion policies and fusion dropout
# ------------------------------------------------------------------------------------------

def nearest_reference(probabilities: torch.Tensor, pixels: torch.Tensor) -> np.ndarray:
    """(B, C, H, W), (B, N, 2) -> (B, N, C) in numpy: np.rint to the nearest pixel, zeros off the image."""
    probabilities, pixels = probabilities.detach().numpy(), pixels.numpy()
    b, c, h, w = probabilities.shape
    u, v = np.rint(pixels[..., 0]).astype(int), np.rint(pixels[..., 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros((*pixels.shape[:2], c), dtype=np.float32)
    for scene in range(b):
        rows = np.nonzero(inside[scene])[0]
        out[scene, rows] = probabilities[scene][:, v[scene, rows], u[scene, rows]].T
    return out


def drawn(values: np.ndarray, index: torch.Tensor) -> torch.Tensor:
    """(B, N, C) per-point values -> (B, K, n, C) at the drawn points."""
    return torch.from_numpy(np.stack([values[b][index[b].numpy()] for b in range(len(values))]))


@pytest.mark.parametrize("train, test", [("aux", "dl3"), ("dl3", "dl3+aux"), ("aux", "aux")])
def test_training_fuses_fusion_train_and_evaluation_fusion_test(train, test):
    stage = refiner(SEG, fusion_train=train, fusion_test=test, fusion_dropout=0.0)
    batch = with_segmentation(with_proposals(camera_batch()))
    pixels = batch["point_pixels"]
    u, v = torch.round(pixels[..., 0]), torch.round(pixels[..., 1])
    on_image = (u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT)
    assert on_image.any() and (~on_image).any()  # the room reaches past the image: both cases are exercised
    dl3, aux = batch[f"{SEG}_dl3_logits"].softmax(1), batch[f"{SEG}_aux_logits"].softmax(1)
    heads = {"dl3": dl3, "aux": aux, "dl3+aux": 0.5 * (dl3 + aux)}
    for mode, source in (("train", train), ("eval", test)):
        getattr(stage, mode)()
        rois = stage.roi_features(batch)
        assert rois.fused_source == source and rois.fusion_kept.all()
        expected = drawn(nearest_reference(heads[source], pixels), rois.point_index)
        torch.testing.assert_close(rois.features[..., 9:], expected, rtol=0, atol=1e-6)
        for other in set(heads) - {source}:
            assert not torch.allclose(rois.features[..., 9:], drawn(nearest_reference(heads[other], pixels),
                                                                     rois.point_index))


def test_dl3_features_are_sampled_bilinearly_at_the_exact_pixel():
    stage = refiner(SEG, fusion_train="dl3_features", fusion_test="dl3_features", fusion_dropout=0.0).eval()
    batch = with_segmentation(with_proposals(camera_batch()))
    features = batch[f"{SEG}_dl3_features"]
    rois = stage.roi_features(batch)
    assert rois.features.shape[-1] == 9 + 128 and rois.fused_source == "dl3_features"
    # Reference: F.interpolate's align_corners=False bilinear, written out in numpy.
    maps, pixels = features.numpy(), batch["point_pixels"].numpy().astype(np.float64)
    h, w = maps.shape[-2:]
    x = np.clip((pixels[..., 0] + 0.5) * w / WIDTH - 0.5, 0, w - 1)
    y = np.clip((pixels[..., 1] + 0.5) * h / HEIGHT - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    reference = np.zeros((*pixels.shape[:2], 128))
    for b in range(2):
        m = maps[b].transpose(1, 2, 0)  # (h, w, C)
        reference[b] = ((1 - fy[b]) * ((1 - fx[b]) * m[y0[b], x0[b]] + fx[b] * m[y0[b], x1[b]])
                        + fy[b] * ((1 - fx[b]) * m[y1[b], x0[b]] + fx[b] * m[y1[b], x1[b]]))
    u, v = np.rint(pixels[..., 0]), np.rint(pixels[..., 1])
    reference[~((u >= 0) & (u < WIDTH) & (v >= 0) & (v < HEIGHT))] = 0
    expected = drawn(reference.astype(np.float32), rois.point_index)
    torch.testing.assert_close(rois.features[..., 9:], expected, rtol=0, atol=1e-5)
    # At integer pixels this is exactly F.interpolate onto the image (how DL3 logits reach full size).
    full = F.interpolate(features, size=(HEIGHT, WIDTH), mode="bilinear", align_corners=False)
    grid = torch.tensor([[[0.0, 0.0], [WIDTH - 1.0, HEIGHT - 1.0], [17.0, 30.0], [62.0, 3.0]]]).repeat(2, 1, 1)
    sampled = bilinear_pixel_values(features, grid, (HEIGHT, WIDTH))
    expected = torch.stack([full[:, :, int(vv), int(uu)] for uu, vv in grid[0]], 1)
    torch.testing.assert_close(sampled, expected, rtol=0, atol=1e-5)


@pytest.mark.parametrize("train", ["aux", "dl3_features"])
def test_fusion_test_zeros_withholds_the_2d_input_in_evaluation_only(train):
    stage = refiner(SEG, fusion_train=train, fusion_test="zeros", fusion_dropout=0.0)
    batch = with_segmentation(with_proposals(camera_batch()))
    rois = stage.eval().roi_features(batch)
    width = 128 if train == "dl3_features" else NUM_SEG_CLASSES
    assert rois.fused_source == "zeros" and rois.features.shape[-1] == 9 + width
    assert not rois.features[..., 9:].any() and rois.features[..., :9].any()
    # The geometric part is what the fused evaluation sees (the same seeded draws).
    fused = refiner(SEG, fusion_train=train, fusion_test=train, fusion_dropout=0.0).eval().roi_features(batch)
    torch.testing.assert_close(rois.features[..., :9], fused.features[..., :9], rtol=0, atol=0)
    assert fused.features[..., 9:].any()
    # Training still fuses fusion_train; a zeros evaluation needs no 2D stage in the batch.
    assert stage.train().roi_features(batch).features[..., 9:].any()
    assert not stage.eval()(with_proposals(camera_batch()))["refined_iou"].isnan().any()


def test_fusion_test_gt_fuses_the_one_hot_ground_truth_at_the_nearest_pixel():
    stage = refiner(SEG, fusion_train="aux", fusion_test="gt", fusion_dropout=0.0).eval()
    batch = with_proposals(camera_batch())  # no 2D stage needed: the oracle reads seg_gt
    seg_gt = batch["seg_gt"]
    assert (seg_gt == 255).any() and (seg_gt < NUM_SEG_CLASSES).any()
    rois = stage.roi_features(batch)
    assert rois.fused_source == "gt"
    labels = seg_gt.clone()
    one_hot = torch.zeros(seg_gt.shape[0], NUM_SEG_CLASSES, HEIGHT, WIDTH)
    for label in range(NUM_SEG_CLASSES):
        one_hot[:, label] = (labels == label).float()
    expected = drawn(nearest_reference(one_hot, batch["point_pixels"]), rois.point_index)
    fused = rois.features[..., 9:]
    torch.testing.assert_close(fused, expected, rtol=0, atol=0)
    per_point = fused.sum(-1)
    assert ((per_point == 0) | (per_point == 1)).all() and (per_point == 1).any()
    ignored = {**batch, "seg_gt": seg_gt.clone()}
    ignored["seg_gt"][0] = 255  # scene 0 unlabelled: its points read zeros, scene 1 is unchanged
    again = stage.roi_features(ignored).features[..., 9:]
    assert not again[0].any() and fused[0].any()
    torch.testing.assert_close(again[1], fused[1], rtol=0, atol=0)
    with pytest.raises(ValueError, match="has no \\['seg_gt'\\]"):
        stage({key: value for key, value in batch.items() if key != "seg_gt"})
    with pytest.raises(ValueError, match="trained the Refiner on DL3 features"):
        Refiner(tiny_network(137), segmentation_stage=SEG, fusion_train="dl3_features", fusion_test="gt")


def test_fusion_dropout_zeroes_exactly_the_chosen_scenes():
    stage = refiner(SEG, fusion_train="aux", fusion_dropout=0.5).train()
    batch = with_segmentation(with_proposals(camera_batch(batch=4)))
    rois = stage.roi_features(batch, torch.Generator().manual_seed(5))
    kept = rois.fusion_kept
    assert kept.sum() == 2  # exactly half of an even batch
    fused = rois.features[..., 9:]
    assert not fused[~kept].any()
    expected = drawn(nearest_reference(batch[f"{SEG}_aux_logits"].softmax(1), batch["point_pixels"]), rois.point_index)
    torch.testing.assert_close(fused[kept], expected[kept], rtol=0, atol=1e-6)
    assert fused[kept].any()
    # The geometric part is never dropped; evaluation fuses every scene.
    assert rois.features[~kept][..., :9].any()
    assert stage.eval().roi_features(batch).fusion_kept.all()


@pytest.mark.parametrize("fusion_gradient", [True, False])
def test_gradients_reach_the_fused_2d_predictions_unless_detached(fusion_gradient):
    stage = refiner(SEG, fusion_train="aux", fusion_dropout=0.0, fusion_gradient=fusion_gradient).train()
    batch = with_segmentation(with_proposals(camera_batch()))
    batch[f"{SEG}_aux_logits"].requires_grad_(True)
    batch["proposal_boxes"].requires_grad_(True)
    output = stage(batch)
    stage.compute_loss({**batch, **output})["loss"].backward()
    reached = batch[f"{SEG}_aux_logits"].grad
    assert (reached is not None and reached.abs().sum() > 0) == fusion_gradient
    assert batch["proposal_boxes"].grad.abs().sum() > 0  # the geometric features' path stays either way
    if not fusion_gradient:  # detached, not zeroed: the values fused are the same
        fused = refiner(SEG, fusion_train="aux", fusion_dropout=0.0).train()
        torch.manual_seed(0)
        a = fused.roi_features(batch).features
        torch.manual_seed(0)
        b = stage.roi_features(batch).features
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="fusion_gradient must be true or false"):
        refiner(SEG, fusion_gradient="no")


# ------------------------------------------------------------------------------------------
# Errors and configuration
# ------------------------------------------------------------------------------------------

def test_bad_inputs_name_what_is_wrong():
    batch = with_proposals(camera_batch())
    with pytest.raises(ValueError, match="put a proposer stage before the refiner"):
        refiner()(camera_batch())
    nan = {**batch, "proposal_boxes": batch["proposal_boxes"].clone()}
    nan["proposal_boxes"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="proposal_boxes holds NaN"):
        refiner()(nan)
    with pytest.raises(ValueError, match=r"proposal_boxes must be \(B, K, 7\)"):
        refiner()({**batch, "proposal_boxes": batch["proposal_boxes"][..., :6]})
    with pytest.raises(ValueError, match="proposal_class_probs must be"):
        refiner()({**batch, "proposal_class_probs": batch["proposal_class_probs"][..., :5]})
    with pytest.raises(ValueError, match="put the seg3dto2d stage before the refiner"):
        refiner(SEG)(batch)
    with pytest.raises(ValueError, match="in_channels=20"):
        Refiner(tiny_network(9), segmentation_stage=SEG)
    with pytest.raises(ValueError, match="in_channels=137"):
        Refiner(tiny_network(9), segmentation_stage=SEG, fusion_train="dl3_features", fusion_test="dl3_features")
    with pytest.raises(ValueError, match="must be used in both or neither"):
        Refiner(tiny_network(137), segmentation_stage=SEG, fusion_train="dl3_features", fusion_test="dl3")
    with pytest.raises(ValueError, match="fusion_test must be one of"):
        refiner(SEG, fusion_test="dl4")
    with pytest.raises(ValueError, match="score_mode"):
        refiner(score_mode="best")
    with pytest.raises(ValueError, match="compute_loss"):
        refiner().compute_loss(batch)


def test_configs_build_and_name_every_argument():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from mtc.engine.build import fill_input_widths

    documented = set(OmegaConf.load(CONF / "pointnet.yaml"))
    arguments = set(inspect.signature(Refiner.__init__).parameters) - {"self", "class_names",
                                                                       "eval_iou_thresholds"}
    assert arguments <= documented, arguments - documented
    network = set(OmegaConf.load(CONF / "pointnet.yaml").network) - {"_target_"}
    assert network == set(inspect.signature(RefinerPointNet.__init__).parameters) - {"self"}
    with initialize_config_dir(config_dir=str(CONF.parent), version_base=None):
        for name in ("pointnet", "pointnet_small"):
            node = OmegaConf.to_container(compose(config_name=f"refiner/{name}").refiner, resolve=True)
            assert node.pop("ckpt") is None
            assert node["network"]["in_channels"] is None  # set by the build from what the refiner fuses
            fill_input_widths(OmegaConf.create({"data": {}}), "refiner", node)
            stage = instantiate(node)
            assert isinstance(stage, Refiner) and stage.network.in_channels == 9
            # The paper's Refiner labels with its class head; the synthetic rooms' with both heads.
            assert stage.class_source == {"pointnet": "refiner", "pointnet_small": "product"}[name]
            # A checkpoint's stored configuration from before the key: evaluated as it was then.
            del node["class_source"]
            assert instantiate(node).class_source == "refiner"

"""3D-to-2D fusion map (mtc.models.fusion): a naive loop reference, analytic cases, gradients, real scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.data.seg_gt import point_seg_labels
from mtc.data.sunrgbd import SUNRGBDReader
from mtc.geometry import points_in_boxes
from mtc.models.fusion import (
    FUSION_SAMPLINGS,
    ProposalFusion,
    fusion_channels,
    fusion_feature_map,
    sampling_priorities,
    select_fusion_points,
)

C = 3  # classes in the small cases


# Small tensors: one torch thread (see the fixture in conftest.py).
pytestmark = pytest.mark.usefixtures("single_torch_thread")


# ------------------------------------------------------------------------------------------
# The reference: the rules of the module doc written as plain Python loops
# ------------------------------------------------------------------------------------------

def reference_geometric_feature(point, box) -> list[float]:
    """g_i from the paper's definition, in float64 Python: canonical xyz, then the 6 face distances."""
    x, y, z, dx, dy, dz, yaw = (float(v) for v in box)
    ox, oy, oz = float(point[0]) - x, float(point[1]) - y, float(point[2]) - z
    lx = ox * math.cos(yaw) + oy * math.sin(yaw)
    ly = -ox * math.sin(yaw) + oy * math.cos(yaw)
    return [lx, ly, oz, dx / 2 - lx, dx / 2 + lx, dy / 2 - ly, dy / 2 + ly, dz / 2 - oz, dz / 2 + oz]


def reference_fusion(points, pixels, valid, boxes, probs, confidence, image_hw, n, seed, sampling="assigned"):
    """Loops over scenes, points and proposals. Returns (map float64, list of (b, point, proposal, pixel))."""
    batch, num_points = points.shape[:2]
    num_proposals, num_classes = probs.shape[1:]
    height, width = image_hw
    generator = torch.Generator().manual_seed(seed)
    priorities = sampling_priorities(batch, num_points, generator)
    out = np.zeros((batch, num_classes + 9, height, width))
    chosen = []
    for b in range(batch):
        inside = points_in_boxes(points[b, :, :3], boxes[b]) if num_proposals else None
        ranked = sorted(range(num_proposals), key=lambda k: (-float(confidence[b, k]), k))
        assigned = {}
        for i in range(num_points):
            if valid is not None and not bool(valid[b, i]):
                continue
            u, v = round(float(pixels[b, i, 0])), round(float(pixels[b, i, 1]))  # half to even, as torch
            if not (0 <= u < width and 0 <= v < height):
                continue
            for k in ranked:
                if bool(inside[i, k]):
                    assigned[i] = (k, v * width + u)
                    break
        drawn = None  # "assigned": each proposal's first n assigned points
        if sampling == "contained" and num_proposals and assigned:
            # Each proposal draws n of all the usable points it contains, in its own random order: one
            # permutation of the scene's (point, proposal) pairs, enumerated point by point.
            pairs = [(i, k) for i in sorted(assigned) for k in range(num_proposals) if bool(inside[i, k])]
            key = torch.randperm(len(pairs), generator=generator).tolist()
            drawn = set()
            for k in range(num_proposals):
                own = sorted((key[j], i) for j, (i, kk) in enumerate(pairs) if kk == k)
                drawn.update(i for _, i in own[:n])
        written = set()
        for k in ranked:
            members = sorted((i for i, (kk, _) in assigned.items() if kk == k), key=lambda i: int(priorities[b, i]))
            for i in (members[:n] if drawn is None else [i for i in members if i in drawn]):
                pixel = assigned[i][1]
                if pixel in written:
                    continue
                written.add(pixel)
                chosen.append((b, i, k, pixel))
                v, u = divmod(pixel, width)
                out[b, :num_classes, v, u] = probs[b, k].double().numpy()
                out[b, num_classes:, v, u] = reference_geometric_feature(points[b, i], boxes[b, k])
    return out, chosen


def random_scene(seed: int, batch: int, num_points: int, num_proposals: int, height: int, width: int,
                 tie_confidences: bool = False, with_invalid: bool = False):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(batch, num_points, 4, generator=g) * torch.tensor([4.0, 4.0, 2.0, 1.0]) - torch.tensor(
        [2.0, 2.0, 1.0, 0.0])
    # Pixels land inside and a little outside the image; few pixels so that points collide.
    pixels = torch.rand(batch, num_points, 2, generator=g) * torch.tensor([width + 1.0, height + 1.0]) - 0.7
    centres = torch.rand(batch, num_proposals, 3, generator=g) * 3 - 1.5
    sizes = torch.rand(batch, num_proposals, 3, generator=g) * 2.5 + 0.3
    yaw = torch.rand(batch, num_proposals, 1, generator=g) * 2 * math.pi - math.pi
    boxes = torch.cat([centres, sizes, yaw], -1)
    probs = torch.softmax(torch.randn(batch, num_proposals, C, generator=g), -1)
    if tie_confidences:
        confidence = torch.randint(0, 3, (batch, num_proposals), generator=g).float() / 2
    else:
        confidence = torch.rand(batch, num_proposals, generator=g)
    valid = None
    if with_invalid:
        valid = torch.rand(batch, num_points, generator=g) > 0.2
        points[~valid] = float("nan")  # padding may hold anything
        pixels[~valid] = float("nan")
    return points, pixels, valid, boxes, probs, confidence


# ------------------------------------------------------------------------------------------
# Exact agreement with the reference
# ------------------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 31), batch=st.integers(1, 3), num_points=st.integers(0, 60),
       num_proposals=st.integers(0, 7), height=st.integers(1, 9), width=st.integers(1, 9), n=st.integers(1, 6),
       tie_confidences=st.booleans(), with_invalid=st.booleans(), sampling=st.sampled_from(FUSION_SAMPLINGS))
def test_matches_loop_reference(seed, batch, num_points, num_proposals, height, width, n, tie_confidences,
                                with_invalid, sampling):
    points, pixels, valid, boxes, probs, confidence = random_scene(
        seed, batch, num_points, num_proposals, height, width, tie_confidences, with_invalid)
    expected, chosen = reference_fusion(points, pixels, valid, boxes, probs, confidence, (height, width), n, seed,
                                        sampling)
    selection = select_fusion_points(points, pixels, valid, boxes, confidence, (height, width), n,
                                     torch.Generator().manual_seed(seed), sampling)
    got_chosen = sorted(zip(*(t.tolist() for t in selection)))
    assert got_chosen == sorted(chosen)

    fused = fusion_feature_map(points, pixels, valid, boxes, probs, confidence, (height, width), n,
                               torch.Generator().manual_seed(seed), sampling)
    assert fused.shape == (batch, C + 9, height, width) and fused.dtype == torch.float32
    # Class channels are copies: exactly equal. Geometric ones: float32 vs the float64 reference.
    np.testing.assert_array_equal(fused[:, :C].numpy(), expected[:, :C].astype(np.float32))
    np.testing.assert_allclose(fused[:, C:].numpy(), expected[:, C:], atol=2e-6)
    written = np.zeros((batch, height * width), dtype=bool)
    for b, _, _, pixel in chosen:
        written[b, pixel] = True
    assert not fused.reshape(batch, C + 9, -1).permute(0, 2, 1)[torch.from_numpy(~written)].any()


def test_batch_equals_scene_by_scene():
    points, pixels, valid, boxes, probs, confidence = random_scene(3, 3, 80, 6, 7, 8, with_invalid=True)
    together = fusion_feature_map(points, pixels, valid, boxes, probs, confidence, (7, 8), 4,
                                  torch.Generator().manual_seed(11))
    generator = torch.Generator().manual_seed(11)  # scenes draw their priorities in order
    for b in range(3):
        alone = fusion_feature_map(points[b:b + 1], pixels[b:b + 1], valid[b:b + 1], boxes[b:b + 1], probs[b:b + 1],
                                   confidence[b:b + 1], (7, 8), 4, generator)
        torch.testing.assert_close(together[b:b + 1], alone, rtol=0, atol=0)


# ------------------------------------------------------------------------------------------
# Analytic cases
# ------------------------------------------------------------------------------------------

def one_scene(points, pixels, boxes, probs, confidence):
    as_tensor = lambda values: torch.tensor(values, dtype=torch.float32)[None]  # noqa: E731
    return as_tensor(points), as_tensor(pixels), as_tensor(boxes), as_tensor(probs), as_tensor(confidence)


def test_single_point_gets_class_distribution_and_canonical_geometry():
    # A box at (1, 2, 0.5) of sizes (2, 1, 1) turned by 90 degrees: its heading is +y.
    points, pixels, boxes, probs, confidence = one_scene(
        [[1.2, 2.3, 0.4]], [[2.4, 1.6]], [[1.0, 2.0, 0.5, 2.0, 1.0, 1.0, math.pi / 2]], [[0.2, 0.5, 0.3]], [0.9])
    fused = fusion_feature_map(points, pixels, None, boxes, probs, confidence, (3, 4), 8)
    # (u, v) = (2.4, 1.6) rounds to column 2, row 2.
    assert (fused[0].abs().sum(0) > 0).nonzero().tolist() == [[2, 2]]
    # Offset (0.2, 0.3, -0.1): 0.3 along the heading (+y), -0.2 across it (local +y is world -x), -0.1 up.
    x, y, z = 0.3, -0.2, -0.1
    expected = [0.2, 0.5, 0.3, x, y, z, 1 - x, 1 + x, 0.5 - y, 0.5 + y, 0.5 - z, 0.5 + z]
    torch.testing.assert_close(fused[0, :, 2, 2], torch.tensor(expected), atol=1e-6, rtol=0)


def test_overlapping_point_takes_highest_confidence_proposal():
    box_a = [0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]
    box_b = [0.5, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]
    points, pixels, boxes, probs, _ = one_scene([[0.2, 0.0, 0.0]], [[0.0, 0.0]], [box_a, box_b],
                                                [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [0.0, 0.0])
    for confidence, winner in (([0.3, 0.7], 1), ([0.7, 0.3], 0), ([0.5, 0.5], 0)):  # ties: lower index
        fused = fusion_feature_map(points, pixels, None, boxes, probs, torch.tensor([confidence]), (1, 1), 1)
        assert fused[0, :C, 0, 0].argmax().item() == winner
        x_local = 0.2 - [0.0, 0.5][winner]
        assert fused[0, C, 0, 0].item() == pytest.approx(x_local, abs=1e-6)


def test_assignment_happens_before_sampling():
    # Box A (high confidence) holds points 0-9; box B (low) holds them too and points 10-12.
    # Assigning first leaves B exactly its own 3 points whatever the draw; n = 5 > 3.
    xs = [0.1 * i for i in range(10)] + [3.0, 3.1, 3.2]
    points = torch.tensor([[[x, 0.0, 0.0] for x in xs]])
    pixels = torch.tensor([[[float(i), 0.0] for i in range(13)]])
    boxes = torch.tensor([[[0.45, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], [1.6, 0.0, 0.0, 4.0, 1.0, 1.0, 0.0]]])
    probs = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    confidence = torch.tensor([[0.9, 0.1]])
    for seed in range(5):
        selection = select_fusion_points(points, pixels, None, boxes, confidence, (1, 13), 5,
                                         torch.Generator().manual_seed(seed))
        from_b = sorted(p for p, k in zip(selection.point.tolist(), selection.proposal.tolist()) if k == 1)
        from_a = [p for p, k in zip(selection.point.tolist(), selection.proposal.tolist()) if k == 0]
        assert from_b == [10, 11, 12]
        assert len(from_a) == 5 and set(from_a) <= set(range(10))


def test_contained_sampling_draws_among_all_points_of_each_proposal():
    # The scene of the test above: A (high confidence) holds points 0-9, B (low) them and 10-12.
    # "contained": B draws 5 of its 13 points, A 5 of its 10, each at random; every drawn point in A
    # is written with A's features, so B writes only the ones of 10-12 it drew, and the map holds up
    # to 10 points. Whatever the draws, A's 5 are among them.
    xs = [0.1 * i for i in range(10)] + [3.0, 3.1, 3.2]
    points = torch.tensor([[[x, 0.0, 0.0] for x in xs]])
    pixels = torch.tensor([[[float(i), 0.0] for i in range(13)]])
    boxes = torch.tensor([[[0.45, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], [1.6, 0.0, 0.0, 4.0, 1.0, 1.0, 0.0]]])
    confidence = torch.tensor([[0.9, 0.1]])
    sizes = set()
    for seed in range(20):
        selection = select_fusion_points(points, pixels, None, boxes, confidence, (1, 13), 5,
                                         torch.Generator().manual_seed(seed), "contained")
        pairs = list(zip(selection.point.tolist(), selection.proposal.tolist()))
        assert all((p < 10) == (k == 0) for p, k in pairs)  # the assignment rule holds for every point
        assert 5 <= sum(k == 0 for _, k in pairs) <= 10 and sum(k == 1 for _, k in pairs) <= 3
        sizes.add(len(pairs))
    assert len(sizes) > 1 and max(sizes) > 5  # A's count grows with B's draws among its points
    # With n at least every point, both rules draw everything: the same selection.
    for seed in range(3):
        both = [select_fusion_points(points, pixels, None, boxes, confidence, (1, 13), 13,
                                     torch.Generator().manual_seed(seed), sampling) for sampling in FUSION_SAMPLINGS]
        assert [t.tolist() for t in both[0]] == [t.tolist() for t in both[1]]


def test_up_to_n_points_per_proposal_follow_the_priorities():
    points = torch.tensor([[[0.01 * i, 0.0, 0.0] for i in range(30)]])
    pixels = torch.tensor([[[float(i), 0.0] for i in range(30)]])
    boxes = torch.tensor([[[0.15, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    probs, confidence = torch.tensor([[[0.2, 0.3, 0.5]]]), torch.tensor([[0.5]])
    for n in (1, 7, 30, 100):
        fused = fusion_feature_map(points, pixels, None, boxes, probs, confidence, (1, 30), n,
                                   torch.Generator().manual_seed(4))
        written = (fused[0].abs().sum(0)[0] > 0).nonzero()[:, 0].tolist()
        priorities = sampling_priorities(1, 30, torch.Generator().manual_seed(4))[0]
        assert written == sorted(torch.argsort(priorities)[:min(n, 30)].tolist())
    different = [fusion_feature_map(points, pixels, None, boxes, probs, confidence, (1, 30), 5,
                                    torch.Generator().manual_seed(seed)) for seed in (0, 1)]
    assert not torch.equal(*different)


def test_pixel_conflicts_keep_higher_confidence_then_higher_priority():
    # Points 0 and 1 share pixel (0, 0): 0 in the low-confidence box, 1 in the high one.
    # Points 2 and 3 share pixel (1, 0) and the same box: the lower priority value wins.
    points = torch.tensor([[[5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]]])
    pixels = torch.tensor([[[0.0, 0.0], [0.2, -0.3], [1.0, 0.0], [1.4, 0.4]]])
    boxes = torch.tensor([[[5.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    probs = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    confidence = torch.tensor([[0.2, 0.8]])
    for seed in range(6):
        selection = select_fusion_points(points, pixels, None, boxes, confidence, (1, 2), 4,
                                         torch.Generator().manual_seed(seed))
        priorities = sampling_priorities(1, 4, torch.Generator().manual_seed(seed))[0]
        winner_23 = 2 if priorities[2] < priorities[3] else 3
        assert dict(zip(selection.pixel.tolist(), selection.point.tolist())) == {0: 1, 1: winner_23}


def test_half_pixels_round_to_even_like_the_reader():
    points = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]]])
    pixels = torch.tensor([[[0.5, 0.0], [1.5, 0.0], [2.5, 1.5]]])
    boxes = torch.tensor([[[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    selection = select_fusion_points(points, pixels, None, boxes, torch.tensor([[1.0]]), (3, 4), 3)
    expected_uv = np.rint(pixels[0].numpy())  # (0, 0), (2, 0), (2, 2)
    assert sorted(selection.pixel.tolist()) == sorted((expected_uv[:, 1] * 4 + expected_uv[:, 0]).astype(int).tolist())
    # Integer pixels are taken as they are.
    integer = select_fusion_points(points, torch.from_numpy(expected_uv).long()[None], None, boxes,
                                   torch.tensor([[1.0]]), (3, 4), 3)
    assert sorted(integer.pixel.tolist()) == sorted(selection.pixel.tolist())


def test_invalid_and_off_image_points_are_skipped_before_sampling():
    # Five points in one box, n = 2. Points 0-2 are off the image or invalid: the two drawn must be 3 and 4.
    points = torch.tensor([[[0.1 * i, 0.0, 0.0] for i in range(5)]])
    pixels = torch.tensor([[[-0.6, 0.0], [4.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])  # W = 4
    valid = torch.tensor([[True, True, False, True, True]])
    boxes = torch.tensor([[[0.2, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]]])
    for seed in range(5):
        selection = select_fusion_points(points, pixels, valid, boxes, torch.tensor([[1.0]]), (1, 4), 2,
                                         torch.Generator().manual_seed(seed))
        assert sorted(selection.point.tolist()) == [3, 4]


def test_points_outside_every_proposal_and_empty_inputs_give_zeros():
    points, pixels, boxes, probs, confidence = one_scene([[9.0, 9.0, 9.0]], [[0.0, 0.0]],
                                                         [[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]], [[1.0, 0, 0]], [1.0])
    assert not fusion_feature_map(points, pixels, None, boxes, probs, confidence, (2, 2), 4).any()
    no_proposals = fusion_feature_map(points, pixels, None, boxes[:, :0], probs[:, :0], confidence[:, :0], (2, 2), 4)
    assert no_proposals.shape == (1, C + 9, 2, 2) and not no_proposals.any()
    no_points = fusion_feature_map(points[:, :0], pixels[:, :0], None, boxes, probs, confidence, (2, 2), 4)
    assert no_points.shape == (1, C + 9, 2, 2) and not no_points.any()
    for sampling in FUSION_SAMPLINGS:  # a batch of no scenes: an empty map, not a failed torch.stack
        no_scenes = fusion_feature_map(points[:0], pixels[:0], None, boxes[:0], probs[:0], confidence[:0], (2, 2), 4,
                                       sampling=sampling)
        assert no_scenes.shape == (0, C + 9, 2, 2)


# ------------------------------------------------------------------------------------------
# Gradients
# ------------------------------------------------------------------------------------------

def test_gradients_match_finite_differences():
    points, pixels, _, boxes, probs, confidence = random_scene(5, 2, 40, 4, 6, 6)
    points, boxes, probs = points.double(), boxes.double(), probs.double()

    def fused(probs_, boxes_):  # a fresh generator each call: the same selection under perturbation
        return fusion_feature_map(points, pixels, None, boxes_, probs_, confidence, (6, 6), 5,
                                  torch.Generator().manual_seed(0))

    assert fused(probs, boxes).abs().sum() > 0
    assert torch.autograd.gradcheck(fused, (probs.requires_grad_(), boxes.requires_grad_()), eps=1e-6, atol=1e-7)


def test_gradients_reach_an_upstream_layer():
    torch.manual_seed(0)
    points, pixels, _, boxes, _, confidence = random_scene(6, 2, 200, 5, 10, 10)
    head = torch.nn.Linear(8, C + 7)
    proposal_features = torch.randn(2, 5, 8)
    out = head(proposal_features)
    probs = torch.softmax(out[..., :C], -1)
    predicted_boxes = boxes + 0.01 * out[..., C:]  # residuals on the proposals
    fused = fusion_feature_map(points, pixels, None, predicted_boxes, probs, confidence, (10, 10), 16)
    (fused * torch.randn_like(fused)).sum().backward()
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
    # Rows of the head feeding the classes and every box parameter all get gradient.
    assert (head.weight.grad.abs().sum(1) > 0).all()


def test_backward_repeats_bitwise_on_two_threads():
    """Thousands of pixels read one proposal, so its gradient is a sum over all of them. PyTorch's CPU
    backward of advanced indexing (``probs[batch, proposal]``) adds those with float atomics from
    every thread once it has >= 32768 values: the order, and so the last bits, changed from run to run
    (100 of 100 backward passes differed), and a training diverged from its own rerun."""
    side = 192
    v, u = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    pixels = torch.stack([u, v], -1).reshape(1, -1, 2).float()  # one point per pixel
    g = torch.Generator().manual_seed(0)
    points = torch.rand(1, side * side, 3, generator=g) - 0.5
    boxes = torch.tensor([[[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0], [0.1, 0.0, 0.0, 0.4, 0.4, 0.4, 0.3]]],
                         requires_grad=True)  # every point in the first, which wins them all
    probs = torch.softmax(torch.randn(1, 2, C, generator=g), -1).requires_grad_()
    upstream = torch.randn(1, fusion_channels(C), side, side, generator=g)
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        grads = []
        for _ in range(8):
            fused = fusion_feature_map(points, pixels, None, boxes, probs, torch.tensor([[0.9, 0.2]]),
                                       (side, side), side * side, torch.Generator().manual_seed(0))
            grads.append(torch.autograd.grad((fused * upstream).sum(), (probs, boxes)))
    finally:
        torch.set_num_threads(previous)
    assert fused[0, :C].abs().sum(0).gt(0).float().mean() == 1.0  # every pixel drawn
    for grad_probs, grad_boxes in grads[1:]:
        assert torch.equal(grad_probs, grads[0][0]) and torch.equal(grad_boxes, grads[0][1])


# ------------------------------------------------------------------------------------------
# The module, its modes, and bad input
# ------------------------------------------------------------------------------------------

def test_the_gradient_switch_keeps_the_map_and_cuts_what_reaches_the_proposals():
    points, pixels, _, boxes, probs, confidence = random_scene(8, 2, 60, 4, 6, 6)
    maps, grads = {}, {}
    for gradient in (True, False):
        leaves = [t.clone().requires_grad_() for t in (boxes, probs, confidence)]
        module = ProposalFusion(4, gradient=gradient)
        maps[gradient] = module(points, pixels, None, *leaves, (6, 6), generator=torch.Generator().manual_seed(3))
        if maps[gradient].requires_grad:
            (maps[gradient] * torch.randn_like(maps[gradient])).sum().backward()
        grads[gradient] = [leaf.grad for leaf in leaves]
    torch.testing.assert_close(maps[True], maps[False], rtol=0, atol=0)
    assert maps[True].any() and grads[True][0].abs().sum() > 0 and grads[True][1].abs().sum() > 0
    assert not maps[False].requires_grad and all(grad is None for grad in grads[False])
    assert "gradient=False" in repr(ProposalFusion(4, gradient=False)) and "gradient" not in repr(ProposalFusion(4))


def test_module_modes():
    points, pixels, valid, boxes, probs, confidence = random_scene(7, 2, 50, 4, 5, 6, with_invalid=True)
    args = (points, pixels, valid, boxes, probs, confidence, (5, 6))
    fuse = ProposalFusion(points_per_proposal=4)(*args, generator=torch.Generator().manual_seed(1))
    reference = fusion_feature_map(*args, 4, torch.Generator().manual_seed(1))
    torch.testing.assert_close(fuse, reference, rtol=0, atol=0)
    assert fuse.any()
    for module in (ProposalFusion(4, enabled=False), ProposalFusion(4, mode="zeros")):
        zeros = module(*args)
        assert zeros.shape == fuse.shape and not zeros.any() and module.out_channels(C) == fusion_channels(C)
    for module in (ProposalFusion(4, mode="drop"), ProposalFusion(4, enabled=False, mode="drop")):
        dropped = module(*args)
        assert dropped.shape == (2, 0, 5, 6) and module.out_channels(C) == 0
        assert torch.cat([torch.zeros(2, 4, 5, 6), dropped], 1).shape == (2, 4, 5, 6)
    contained = ProposalFusion(4, sampling="contained")
    torch.testing.assert_close(contained(*args, generator=torch.Generator().manual_seed(1)),
                               fusion_feature_map(*args, 4, torch.Generator().manual_seed(1), "contained"),
                               rtol=0, atol=0)
    assert "sampling='contained'" in repr(contained)
    with pytest.raises(ValueError, match="mode"):
        ProposalFusion(4, mode="off")
    with pytest.raises(ValueError, match="points_per_proposal"):
        ProposalFusion(0)
    with pytest.raises(ValueError, match=r"fusion sampling must be one of \('assigned', 'contained'\), got 'all'"):
        ProposalFusion(4, sampling="all")
    with pytest.raises(ValueError, match="fusion_feature_map: sampling must be one of"):
        fusion_feature_map(*args, 4, None, "all")


def test_evaluation_draws_its_own_number_of_points_per_proposal():
    """The paper trains with 512 points per proposal and evaluates Tables 1, 5, 6 and 8 with 2048."""
    points, pixels, valid, boxes, probs, confidence = random_scene(7, 2, 50, 4, 5, 6, with_invalid=True)
    args = (points, pixels, valid, boxes, probs, confidence, (5, 6))

    def drawn(module):
        return module(*args, generator=torch.Generator().manual_seed(1))

    module = ProposalFusion(2, eval_points_per_proposal=8)
    assert module.training and torch.equal(drawn(module), drawn(ProposalFusion(2)))
    module.eval()
    assert torch.equal(drawn(module), drawn(ProposalFusion(8)))
    assert not torch.equal(drawn(ProposalFusion(2)), drawn(ProposalFusion(8)))  # the count shows in the map
    assert "points_per_proposal=2, eval_points_per_proposal=8" in repr(module)
    assert torch.equal(drawn(ProposalFusion(2).eval()), drawn(ProposalFusion(2)))  # None: the training's n
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=rf"eval_points_per_proposal must be a positive integer, got {bad!r}"):
            ProposalFusion(2, eval_points_per_proposal=bad)


def test_forward_batch_reads_the_batch_contract():
    points, pixels, _, boxes, probs, confidence = random_scene(8, 2, 50, 4, 5, 6)
    batch = {"points": points, "point_pixels": pixels, "image": torch.zeros(2, 4, 5, 6)}
    proposals = {"proposal_boxes": boxes, "proposal_class_probs": probs, "proposal_objectness": confidence}
    got = ProposalFusion(3).forward_batch(batch, proposals, torch.Generator().manual_seed(2))
    expected = fusion_feature_map(points, pixels, None, boxes, probs, confidence, (5, 6), 3,
                                  torch.Generator().manual_seed(2))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


@pytest.mark.parametrize("change, field", [
    (lambda a: a.update(points_xyz=a["points_xyz"][..., :2]), "points_xyz"),
    (lambda a: a.update(point_pixels=a["point_pixels"][:, :-1]), "point_pixels"),
    (lambda a: a.update(point_valid=torch.ones(2, 50)), "point_valid"),
    (lambda a: a.update(proposal_boxes=a["proposal_boxes"][..., :6]), "proposal_boxes"),
    (lambda a: a.update(proposal_class_probs=a["proposal_class_probs"][:, :2]), "proposal_class_probs"),
    (lambda a: a.update(proposal_confidence=a["proposal_confidence"][:1]), "proposal_confidence"),
    (lambda a: a.update(image_hw=(5,)), "image_hw"),
    (lambda a: a.update(image_hw=(5, 0)), "image_hw"),
    (lambda a: a.update(points_per_proposal=0), "points_per_proposal"),
    (lambda a: a["proposal_boxes"].__setitem__((0, 1, 3), float("nan")), "proposal_boxes"),
    (lambda a: a["proposal_class_probs"].__setitem__((1, 0, 0), float("inf")), "proposal_class_probs"),
    (lambda a: a["proposal_confidence"].__setitem__((1, 0), float("nan")), "proposal_confidence"),
    (lambda a: a["points_xyz"].__setitem__((0, 3, 1), float("nan")), "points_xyz"),
    (lambda a: a["point_pixels"].__setitem__((1, 3, 0), float("nan")), "point_pixels"),
])
def test_bad_input_names_the_field(change, field):
    points, pixels, _, boxes, probs, confidence = random_scene(9, 2, 50, 4, 5, 6)
    arguments = dict(points_xyz=points, point_pixels=pixels, point_valid=None, proposal_boxes=boxes,
                     proposal_class_probs=probs, proposal_confidence=confidence, image_hw=(5, 6),
                     points_per_proposal=4)
    change(arguments)
    with pytest.raises(ValueError, match=field):
        fusion_feature_map(**arguments)


# ------------------------------------------------------------------------------------------
# A real scene: with every point drawn, the map's classes are the 2D ground truth's
# ------------------------------------------------------------------------------------------

def test_real_scene_map_agrees_with_generated_segmentation(sunrgbd_mini):
    scene = SUNRGBDReader(sunrgbd_mini).read_scene("000001")
    xyz = scene.points[:, :3].astype(np.float32)
    uv, _ = scene.calib.depth_to_pixel(xyz)
    boxes = torch.from_numpy(scene.boxes.astype(np.float32))[None]
    probs = torch.nn.functional.one_hot(torch.from_numpy(scene.labels), 10).float()[None]
    confidence = torch.linspace(0.9, 0.5, boxes.shape[1])[None]
    height, width = scene.height, scene.width
    fused = fusion_feature_map(torch.from_numpy(xyz)[None], torch.from_numpy(uv.astype(np.float32))[None], None,
                               boxes, probs, confidence, (height, width), points_per_proposal=len(xyz))
    labels = point_seg_labels(xyz, scene.boxes, scene.labels)  # 0 background, k + 1, 255 in several boxes
    flat = scene.pixels[:, 1].astype(np.int64) * width + scene.pixels[:, 0]
    fused_flat = fused[0].reshape(10 + 9, -1)
    written = fused_flat.abs().sum(0) > 0
    single = (labels > 0) & (labels != 255)
    assert single.sum() > 1000  # the scene has objects
    # Every point inside exactly one box paints its pixel with that box's class ...
    assert written[flat[single]].all()
    np.testing.assert_array_equal(fused_flat[:10, flat[single]].argmax(0).numpy(), labels[single] - 1)
    # ... points inside none paint nothing, and every point in several boxes paints its pixel.
    assert not written[flat[labels == 0]].any()
    assert written[flat[labels == 255]].all()
    assert int(written.sum()) == int((labels > 0).sum())
    # The distances to the faces are non-negative: every drawn point lies inside its proposal.
    assert (fused_flat[13:, written] >= -1e-5).all()


def test_the_fusion_map_runs_under_inference_mode_as_validation_does():
    # The containment test runs on a thread pool, whose threads do not inherit inference mode.
    generator = torch.Generator().manual_seed(0)
    points = torch.rand(2, 500, 3, generator=generator) * 4 - 2
    pixels = torch.rand(2, 500, 2, generator=generator) * 30
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.3], [0.5, 0.5, 0.0, 1.0, 1.0, 1.0, 0.0]]).expand(2, 2, 7)
    confidence = torch.tensor([[0.9, 0.2], [0.3, 0.8]])
    from mtc.models.fusion import select_fusion_points

    def select():
        return select_fusion_points(points, pixels, None, boxes, confidence, (32, 32), 64,
                                    generator=torch.Generator().manual_seed(1))

    expected = select()
    with torch.inference_mode():
        got = select()
    assert expected.point.numel() > 0
    for a, b in zip(expected, got):
        assert torch.equal(a, b)

import math

import pytest
import torch

from mtc.data.classes import MEAN_SIZES
from mtc.models.box_coder import BoxCoder
from mtc.models.pointnet2 import PointNet2Backbone
from mtc.models.votenet import ProposalHead, VoteNet, VotingModule
from mtc.models.votenet_loss import VoteNetLoss


def tiny_votenet(input_feature_dim: int = 1) -> VoteNet:
    backbone = PointNet2Backbone(input_feature_dim=input_feature_dim, num_points=(256, 128, 64, 32),
                                 radii=(0.3, 0.6, 1.2, 1.8), num_neighbours=(16, 16, 8, 8),
                                 sa_mlps=((16, 32), (32, 64), (32, 64), (32, 64)), fp_mlps=((64,), (64,)))
    return VoteNet(backbone, VotingModule(64), ProposalHead(num_proposals=32, seed_feature_dim=64))


def room_with_boxes(generator: torch.Generator, batch: int = 2, points: int = 1024):
    """Points sampled on the surfaces of two boxes plus a floor, and those boxes as GT."""
    gt = torch.tensor([[[0.0, 2.0, -0.5, 1.0, 0.6, 0.8, 0.4], [1.5, 3.0, -0.4, 0.5, 0.5, 1.0, -1.0]]]).repeat(batch, 1, 1)
    labels = torch.tensor([[1, 3]]).repeat(batch, 1)
    from mtc.geometry import from_box_frame

    clouds = []
    for b in range(batch):
        parts = []
        for box in gt[b]:
            local = (torch.rand(points // 3, 3, generator=generator) - 0.5) * box[3:6]
            parts.append(from_box_frame(local[None], box[None])[0])
        floor = torch.rand(points - 2 * (points // 3), 3, generator=generator) * torch.tensor([5.0, 5.0, 0.0]) + \
            torch.tensor([-2.5, 0.5, -0.9])
        cloud = torch.cat(parts + [floor])
        height = cloud[:, 2:3] - cloud[:, 2].quantile(0.01)
        clouds.append(torch.cat([cloud, height], 1))
    return torch.stack(clouds), gt, labels, labels >= 0


@pytest.mark.parametrize("yaw", [-3.1, -1.0, 0.0, 0.2617, 1.5, 3.14])
def test_heading_round_trip(yaw):
    coder = BoxCoder()
    value = torch.tensor([yaw], dtype=torch.float64)
    bin_class, residual = coder.encode_heading(value)
    assert 0 <= int(bin_class) < 12 and abs(float(residual)) <= math.pi / 12 + 1e-9
    assert float(coder.decode_heading(bin_class, residual)) == pytest.approx(yaw, abs=1e-9)


def test_size_round_trip():
    coder = BoxCoder()
    sizes = torch.tensor([[2.0, 1.5, 1.0], [0.5, 0.5, 0.8]])
    classes = torch.tensor([0, 3])
    residual = coder.encode_size(sizes, classes)
    torch.testing.assert_close(residual[0], sizes[0] - torch.tensor(MEAN_SIZES[0], dtype=torch.float32))
    torch.testing.assert_close(coder.decode_size(classes, residual), sizes)


def test_forward_shapes_and_painted_channels():
    torch.manual_seed(0)
    net = tiny_votenet(input_feature_dim=1 + 11)
    points = torch.randn(2, 512, 3 + 1 + 11)
    out = net(points)
    assert out["boxes"].shape == (2, 32, 7)
    assert out["class_probs"].shape == (2, 32, 10)
    torch.testing.assert_close(out["class_probs"].sum(-1), torch.ones(2, 32))
    assert out["objectness"].shape == (2, 32) and ((out["objectness"] >= 0) & (out["objectness"] <= 1)).all()
    assert (out["boxes"][..., 3:6] > 0).all()
    assert out["seed_indices"].shape == (2, 128) and out["seed_indices"].max() < 512
    # Seeds are input points: their indices give back their coordinates.
    torch.testing.assert_close(torch.gather(points[..., :3], 1, out["seed_indices"][..., None].expand(-1, -1, 3)),
                               out["seed_xyz"])
    with pytest.raises(ValueError, match="expects 3 \\+ 12"):
        net(torch.randn(2, 512, 4))


def test_cluster_centres_are_fps_over_votes_or_over_seeds_by_mode():
    """VoteNet's --cluster_sampling: vote_fps clusters around FPS-sampled votes, seed_fps around the
    votes of FPS-sampled seeds; one setting for training mode, one for evaluation mode."""
    from mtc.ops import furthest_point_sample, gather_points

    torch.manual_seed(4)
    net = tiny_votenet()
    head = net.proposal_head
    head.cluster_sampling, head.eval_cluster_sampling = "vote_fps", "seed_fps"
    with torch.no_grad():  # votes far from their seeds, so that the two samplings pick other centres
        net.voting.layers[-1].weight.mul_(30.0)
    points = torch.randn(2, 512, 4)
    for training, sampled in ((True, "vote_xyz"), (False, "seed_xyz")):
        out = net.train(training)(points)
        expected = gather_points(out["vote_xyz"], furthest_point_sample(out[sampled], 32))
        torch.testing.assert_close(out["aggregated_xyz"], expected)
        other = "seed_xyz" if sampled == "vote_xyz" else "vote_xyz"
        assert not torch.equal(expected, gather_points(out["vote_xyz"], furthest_point_sample(out[other], 32)))
    with pytest.raises(ValueError, match="eval_cluster_sampling must be one of"):
        ProposalHead(num_proposals=8, seed_feature_dim=64, eval_cluster_sampling="seed")
    two_votes = VoteNet(net.backbone, VotingModule(64, vote_factor=2),
                        ProposalHead(num_proposals=8, seed_feature_dim=64, cluster_sampling="seed_fps"))
    with pytest.raises(ValueError, match="one vote per seed"):
        two_votes.train()(points)


def test_boxes_are_differentiable_in_the_network_parameters():
    torch.manual_seed(1)
    net = tiny_votenet()
    out = net(torch.randn(1, 512, 4))
    out["boxes"].sum().backward()
    head_weight = net.proposal_head.layers[-1].weight
    assert head_weight.grad is not None and head_weight.grad.abs().sum() > 0


def test_loss_targets_on_a_perfect_prediction_are_zero():
    """Votes exactly at the centres and proposals exactly on the GT give (near-)zero regression terms."""
    loss = VoteNetLoss()
    coder = loss.box_coder
    gt = torch.tensor([[[0.0, 2.0, -0.5, 1.0, 0.6, 0.8, 0.4]]])
    labels = torch.tensor([[1]])
    valid = labels >= 0
    seeds = torch.tensor([[[0.1, 2.0, -0.5], [5.0, 5.0, 5.0]]])
    votes = torch.tensor([[[0.0, 2.0, -0.5], [5.0, 5.0, 5.0]]])
    bin_class, residual = coder.encode_heading(gt[..., 6])
    heading_logits = torch.full((1, 1, 12), -20.0)
    heading_logits[0, 0, bin_class] = 20.0
    heading_normalised = torch.zeros(1, 1, 12)
    heading_normalised[0, 0, bin_class] = residual / (math.pi / 12)
    size_logits = torch.full((1, 1, 10), -20.0)
    size_logits[0, 0, 1] = 20.0
    size_normalised = torch.zeros(1, 1, 10, 3)
    size_normalised[0, 0, 1] = coder.encode_size(gt[0, 0, 3:6], torch.tensor(1)) / coder.mean_sizes[1]
    class_logits = torch.full((1, 1, 10), -20.0)
    class_logits[0, 0, 1] = 20.0
    prediction = {
        "seed_xyz": seeds, "vote_xyz": votes, "aggregated_xyz": gt[..., :3].clone(),
        "objectness_logits": torch.tensor([[[-20.0, 20.0]]]), "centre": gt[..., :3].clone(),
        "heading_logits": heading_logits, "heading_residuals_normalised": heading_normalised,
        "size_logits": size_logits, "size_residuals_normalised": size_normalised, "class_logits": class_logits,
    }
    out = loss(prediction, gt, labels, valid)
    for key in ("vote", "objectness", "centre", "heading_cls", "heading_res", "size_cls", "size_res", "semantic"):
        assert float(out[key]) < 1e-5, key
    # A wrong class is charged.
    prediction["class_logits"] = -class_logits
    assert float(loss(prediction, gt, labels, valid)["semantic"]) > 10


def test_vote_loss_of_several_votes_per_seed_is_the_nearest_vote_target_pair():
    """vote_factor F > 1 (VotingModule's option): each seed's F votes, seed-major, against its up to
    3 targets; VoteNet charges the nearest pair (the loss failed on the shape mismatch before)."""
    loss = VoteNetLoss()
    gt = torch.tensor([[[0.0, 2.0, -0.5, 1.0, 0.6, 0.8, 0.4], [0.2, 2.0, -0.5, 1.0, 1.0, 1.0, 0.0]]])
    valid = torch.tensor([[True, True]])
    seeds = torch.tensor([[[0.1, 2.0, -0.5], [5.0, 5.0, 5.0]]])  # the first in both boxes, the second in none
    votes = torch.tensor([[[1.0, 2.0, -0.5], [0.3, 2.0, -0.5], [0.0, 0.0, 0.0], [9.0, 9.0, 9.0]]])  # (1, 2 x 2, 3)
    # Seed 0: vote (0.3, 2, -0.5) is 0.1 from the second box's centre, the nearest of the four pairs.
    assert float(loss.vote_loss(seeds, votes, gt, valid)) == pytest.approx(0.1, abs=1e-6)
    one_vote = votes.reshape(1, 2, 2, 3)[:, :, 0]  # vote_factor 1: the first vote of each seed
    assert float(loss.vote_loss(seeds, one_vote, gt, valid)) == pytest.approx(0.8, abs=1e-6)


def test_conv_init_kaiming_starts_the_point_mlps_as_votenets_sharedmlp():
    """VoteNet's SharedMLP initialises its convs Kaiming-normal (std sqrt(2 / fan_in)), 2.45x
    PyTorch's default; the voting and proposal layers keep PyTorch's."""
    nets = {}
    for conv_init in ("pytorch", "kaiming"):
        torch.manual_seed(0)
        nets[conv_init] = VoteNet(conv_init=conv_init)
    first = {name: net.backbone.set_abstractions[0].mlp[0].weight for name, net in nets.items()}
    fan_in = first["kaiming"].shape[1]
    assert float(first["kaiming"].std()) == pytest.approx(math.sqrt(2 / fan_in), rel=0.1)
    assert float(first["pytorch"].std()) == pytest.approx(math.sqrt(1 / (3 * fan_in)), rel=0.1)
    aggregation = nets["kaiming"].proposal_head.aggregation.mlp[0].weight
    assert float(aggregation.std()) == pytest.approx(math.sqrt(2 / aggregation.shape[1]), rel=0.05)
    for name in ("voting", "proposal_head.layers"):
        a, b = (dict(net.named_parameters()) for net in nets.values())
        assert all(torch.equal(a[key], b[key]) for key in a if key.startswith(name)), name
    with pytest.raises(ValueError, match="conv_init must be one of"):
        VoteNet(conv_init="xavier")


def test_scenes_without_gt_and_padding_do_not_break_the_loss():
    torch.manual_seed(2)
    net = tiny_votenet()
    generator = torch.Generator().manual_seed(0)
    points, gt, labels, valid = room_with_boxes(generator, batch=2, points=512)
    valid[1] = False
    labels[1] = -1
    out = VoteNetLoss()(net(points), gt, labels, valid)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


def test_a_batch_without_any_gt_box_is_all_negatives():
    """M = 0 -- collate's padding when no scene of a batch holds one of the 10 classes -- must not
    crash (a SUN RGB-D validation batch can be such), and costs what invalid padding costs."""
    torch.manual_seed(3)
    net = tiny_votenet()
    points, gt, labels, valid = room_with_boxes(torch.Generator().manual_seed(0), batch=2, points=512)
    prediction = net(points)
    empty = VoteNetLoss()(prediction, gt[:, :0], labels[:, :0], valid[:, :0])
    padded = VoteNetLoss()(prediction, torch.zeros_like(gt), torch.full_like(labels, -1), torch.zeros_like(valid))
    for name in ("loss", "vote", "objectness", "box", "semantic"):
        torch.testing.assert_close(empty[name], padded[name], msg=name)
    assert float(empty["positive_ratio"]) == 0.0 and float(empty["vote"]) == 0.0 and float(empty["box"]) == 0.0
    # Every proposal is a negative: the objectness term is the mean cross-entropy against class 0,
    # weighted 0.2 (VoteNet's negative weight, not normalised away: the mean is over proposals).
    negatives = 0.2 * torch.nn.functional.cross_entropy(prediction["objectness_logits"].transpose(1, 2),
                                                        torch.zeros(2, 32, dtype=torch.long))
    torch.testing.assert_close(empty["objectness"], negatives, rtol=1e-5, atol=1e-6)
    empty["loss"].backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_training_steps_lower_the_loss():
    """The vote loss is the term every seed contributes to, so it falls from the first steps (the box
    terms only count positive proposals and jump while there are few). It falls within ~10 steps and
    then wanders, how depends on the thread count and the CPU (reductions round differently), so the
    test compares the mean of steps 10-29 with the first step: 0.68 with 1 thread, 0.65 with 2 (Zen 1
    VM, 2026-12-22). The earlier statistic, the last 5 of 30 against the first 3, was 0.65 / 0.61 on
    an earlier VM but 0.82 / 0.70 on this one, a failure under `make test`'s one thread per worker."""
    torch.manual_seed(3)
    generator = torch.Generator().manual_seed(3)
    net = tiny_votenet()
    loss_fn = VoteNetLoss()
    points, gt, labels, valid = room_with_boxes(generator, batch=4, points=1024)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    votes, objectness = [], []
    for _ in range(30):
        optimizer.zero_grad()
        out = loss_fn(net(points), gt, labels, valid)
        out["loss"].backward()
        optimizer.step()
        votes.append(float(out["vote"].detach()))
        objectness.append(float(out["objectness"].detach()))
    assert sum(votes[10:]) / len(votes[10:]) < 0.75 * votes[0], votes
    assert sum(objectness[-3:]) / 3 < 0.75 * sum(objectness[:3]) / 3, objectness


def test_the_configs_fps_backend_reaches_every_sampling_call(monkeypatch):
    """conf/proposer/votenet.yaml's one fps_backend key sets the backbone's four levels and the head."""
    from hydra import compose, initialize_config_module
    from hydra.utils import instantiate

    import mtc.models.pointnet2 as pointnet2
    import mtc.models.votenet as votenet

    with initialize_config_module(config_module="mtc.conf", version_base="1.3"):
        cfg = compose("train", overrides=["proposer=votenet_small", "proposer.network.backbone.fps_backend=torch"])
    net = instantiate(cfg.proposer.network, backbone={"input_feature_dim": 1})
    backends = []
    real = pointnet2.furthest_point_sample

    def recording(xyz, num_samples, backend="auto"):
        backends.append(backend)
        return real(xyz, num_samples, backend=backend)

    monkeypatch.setattr(pointnet2, "furthest_point_sample", recording)
    monkeypatch.setattr(votenet, "furthest_point_sample", recording)  # the head's seed_fps
    points, *_ = room_with_boxes(torch.Generator().manual_seed(0), batch=1, points=1024)
    for training in (True, False):  # vote_fps in training, seed_fps in evaluation (the config's)
        backends.clear()
        with torch.no_grad():
            net.train(training)(points)
        assert backends == ["torch"] * 5, training
    with pytest.raises(ValueError, match="fps_backend must be one of"):
        PointNet2Backbone(fps_backend="graph")


def test_nearest_distances_are_exact_and_keep_their_gradient_at_millimetres():
    """VoteNet's nn_distance sums squared differences. torch.cdist's |a|^2 + |b|^2 - 2ab route (25+
    points) was off by up to 2.7x at millimetres in a 6 m room and clamped 6 of 64 to 0, gradient-free."""
    from mtc.models.votenet_loss import nearest

    generator = torch.Generator().manual_seed(0)
    b = torch.rand(2, 40, 3, generator=generator) * 6 - 3
    a = (b[:, :32] + 1e-3 * torch.randn(2, 32, 3, generator=generator)).requires_grad_(True)
    a_to_b, index, b_to_a = nearest(a, b)
    exact = ((a.detach().double()[:, :, None] - b.double()[:, None]) ** 2).sum(-1)
    torch.testing.assert_close(a_to_b.double(), exact.min(-1).values, rtol=1e-6, atol=0)
    assert torch.equal(index, exact.min(-1).indices)
    torch.testing.assert_close(b_to_a.double(), exact.min(1).values, rtol=1e-6, atol=0)
    a_to_b.sum().backward()
    assert (a.grad.abs().sum(-1) > 0).all()  # every near-coincident pair still pulls

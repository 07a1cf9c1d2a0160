"""VoteNet (Qi et al., 2019) in its SUN RGB-D configuration: backbone -> votes -> proposals.

The network is three injected parts -- a :class:`~mtc.models.pointnet2.PointNet2Backbone`, a
:class:`VotingModule` and a :class:`ProposalHead` -- so any of them can be swapped from config.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..data.classes import NUM_CLASSES
from ..ops import FPSBackend, furthest_point_sample
from .box_coder import BoxCoder
from .pointnet2 import PointNet2Backbone, SetAbstraction, init_point_mlps


class VotingModule(nn.Module):
    """Each seed votes for an object centre: an xyz offset and a feature residual (vote_factor = 1).

    Vote features are L2-normalised, as in VoteNet.
    """

    def __init__(self, seed_feature_dim: int = 256, vote_factor: int = 1):
        super().__init__()
        self.vote_factor = int(vote_factor)
        self.seed_feature_dim = int(seed_feature_dim)
        c = self.seed_feature_dim
        self.layers = nn.Sequential(
            nn.Conv1d(c, c, 1), nn.BatchNorm1d(c), nn.ReLU(inplace=True),
            nn.Conv1d(c, c, 1), nn.BatchNorm1d(c), nn.ReLU(inplace=True),
            nn.Conv1d(c, (3 + c) * self.vote_factor, 1),
        )

    def forward(self, seed_xyz: torch.Tensor, seed_features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, s, c = seed_features.shape
        out = self.layers(seed_features.transpose(1, 2)).transpose(1, 2)  # (B, S, vf * (3 + C))
        out = out.reshape(b, s, self.vote_factor, 3 + c)
        vote_xyz = (seed_xyz[:, :, None, :] + out[..., :3]).reshape(b, s * self.vote_factor, 3)
        vote_features = (seed_features[:, :, None, :] + out[..., 3:]).reshape(b, s * self.vote_factor, c)
        vote_features = F.normalize(vote_features, p=2, dim=-1)
        return vote_xyz, vote_features


CLUSTER_SAMPLINGS = ("vote_fps", "seed_fps")


class ProposalHead(nn.Module):
    """Aggregate votes into ``num_proposals`` clusters (ball of 0.3 m) and predict boxes.

    Per proposal it predicts objectness (2), a centre offset (3), heading bin scores and normalised
    residuals (2 x bins), size class scores and normalised residuals (4 x size classes), and class
    scores -- VoteNet's output layout. ``fps_backend``: the clustering's sampling backend (see
    :class:`~mtc.models.pointnet2.SetAbstraction`).

    **Cluster centres** (VoteNet's ``--cluster_sampling``): ``vote_fps`` draws them by furthest
    point sampling over the votes, ``seed_fps`` over the seeds and takes those seeds' votes.
    ``cluster_sampling`` applies in training mode and ``eval_cluster_sampling`` in evaluation mode
    (validation included). VoteNet trains with ``vote_fps`` and its SUN RGB-D evaluation command
    passes ``seed_fps``, as MMDetection3D's VoteNet does (``sample_mod`` ``vote`` / ``seed``); the
    paper does not say. ``seed_fps`` needs one vote per seed (``vote_factor`` 1). The configs
    (conf/proposer/votenet.yaml) evaluate with ``seed_fps``; the constructor's default stays
    ``vote_fps``, so that a checkpoint whose stored configuration predates the option is evaluated
    as it was before.
    """

    def __init__(self, num_classes: int = NUM_CLASSES, num_proposals: int = 256, radius: float = 0.3,
                 num_neighbours: int = 16, seed_feature_dim: int = 256, box_coder: BoxCoder | None = None,
                 fps_backend: FPSBackend = "auto", cluster_sampling: str = "vote_fps",
                 eval_cluster_sampling: str = "vote_fps"):
        super().__init__()
        for name, value in (("cluster_sampling", cluster_sampling), ("eval_cluster_sampling", eval_cluster_sampling)):
            if value not in CLUSTER_SAMPLINGS:
                raise ValueError(f"{name} must be one of {CLUSTER_SAMPLINGS}, got {value!r}")
        self.cluster_sampling = cluster_sampling
        self.eval_cluster_sampling = eval_cluster_sampling
        self.num_classes = int(num_classes)
        self.num_proposals = int(num_proposals)
        self.box_coder = box_coder or BoxCoder()
        self.aggregation = SetAbstraction(num_proposals, radius, num_neighbours, [seed_feature_dim, 128, 128, 128],
                                          fps_backend=fps_backend)
        nh, ns = self.box_coder.num_heading_bins, self.box_coder.num_size_classes
        self.layers = nn.Sequential(
            nn.Conv1d(128, 128, 1), nn.BatchNorm1d(128), nn.ReLU(inplace=True),
            nn.Conv1d(128, 128, 1), nn.BatchNorm1d(128), nn.ReLU(inplace=True),
            nn.Conv1d(128, 2 + 3 + 2 * nh + 4 * ns + self.num_classes, 1),
        )

    def forward(self, vote_xyz: torch.Tensor, vote_features: torch.Tensor,
                seed_xyz: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        centre_indices = None
        if (self.cluster_sampling if self.training else self.eval_cluster_sampling) == "seed_fps":
            if seed_xyz is None or seed_xyz.shape[:2] != vote_xyz.shape[:2]:
                raise ValueError("ProposalHead: seed_fps clusters around the votes of FPS-sampled seeds, so it "
                                 "needs the seeds' xyz and one vote per seed (vote_factor 1), got "
                                 f"{None if seed_xyz is None else tuple(seed_xyz.shape)} seeds for "
                                 f"{tuple(vote_xyz.shape)} votes")
            centre_indices = furthest_point_sample(seed_xyz.detach(), self.num_proposals,
                                                   backend=self.aggregation.fps_backend)
        centres, features, _ = self.aggregation(vote_xyz, vote_features, centre_indices)
        raw = self.layers(features.transpose(1, 2)).transpose(1, 2)  # (B, K, D)
        return self.decode(centres, raw)

    def decode(self, aggregated_xyz: torch.Tensor, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        coder = self.box_coder
        nh, ns = coder.num_heading_bins, coder.num_size_classes
        b, k, _ = raw.shape
        sections = torch.split(raw, [2, 3, nh, nh, ns, 3 * ns, self.num_classes], dim=-1)
        objectness_logits, centre_offset, heading_logits, heading_normalised, size_logits, size_normalised, \
            class_logits = sections
        size_normalised = size_normalised.reshape(b, k, ns, 3)
        heading_residuals = heading_normalised * (math.pi / nh)
        size_residuals = size_normalised * coder.mean_sizes.to(raw.dtype)
        centre = aggregated_xyz + centre_offset
        # Boxes from the most likely heading bin and size class; differentiable in centre and residuals.
        heading_class = heading_logits.argmax(-1)
        size_class = size_logits.argmax(-1)
        heading_residual = torch.gather(heading_residuals, -1, heading_class[..., None])[..., 0]
        size_residual = torch.gather(size_residuals, 2, size_class[..., None, None].expand(b, k, 1, 3))[:, :, 0]
        yaw = coder.decode_heading(heading_class, heading_residual)
        sizes = coder.decode_size(size_class, size_residual).clamp_min(1e-3)
        boxes = torch.cat([centre, sizes, yaw[..., None]], -1)
        return {
            "aggregated_xyz": aggregated_xyz,
            "objectness_logits": objectness_logits,
            "centre": centre,
            "heading_logits": heading_logits,
            "heading_residuals_normalised": heading_normalised,
            "size_logits": size_logits,
            "size_residuals_normalised": size_normalised,
            "class_logits": class_logits,
            "boxes": boxes,
            "objectness": objectness_logits.softmax(-1)[..., 1],
            "class_probs": class_logits.softmax(-1),
        }


class VoteNet(nn.Module):
    """Points (B, N, 3 + F) -> proposals. Parts are injected; defaults build VoteNet for SUN RGB-D.

    ``conv_init``: how the point MLPs (backbone, vote aggregation) start
    (:data:`mtc.models.pointnet2.CONV_INITS`): ``"pytorch"`` (the default, and every result in
    docs/results.md) or ``"kaiming"``, VoteNet's SharedMLP init (Kaiming-normal, fan in); the voting
    and proposal layers keep PyTorch's, as in VoteNet."""

    def __init__(self, backbone: PointNet2Backbone | None = None, voting: VotingModule | None = None,
                 proposal_head: ProposalHead | None = None, conv_init: str = "pytorch"):
        super().__init__()
        self.backbone = backbone or PointNet2Backbone()
        self.voting = voting or VotingModule(self.backbone.out_channels)
        self.proposal_head = proposal_head or ProposalHead(seed_feature_dim=self.backbone.out_channels)
        init_point_mlps(self, conv_init)

    @property
    def box_coder(self) -> BoxCoder:
        return self.proposal_head.box_coder

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        seeds = self.backbone(points)
        vote_xyz, vote_features = self.voting(seeds.seed_xyz, seeds.seed_features)
        out = self.proposal_head(vote_xyz, vote_features, seeds.seed_xyz)
        out.update(seed_xyz=seeds.seed_xyz, seed_indices=seeds.seed_indices, vote_xyz=vote_xyz)
        return out

"""PointNet++ layers and the VoteNet backbone, on :mod:`mtc.ops` (no compiled extensions).

Tensors are channels-last: ``xyz`` (B, N, 3), ``features`` (B, N, C). The shared MLPs run as 1x1
convolutions over (B, C, S, k), as in the reference implementation, so BatchNorm statistics are
taken over points and neighbours alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..ops import (FPS_BACKENDS, FPSBackend, ball_query, furthest_point_sample, gather_points, group_points,
                   interpolate_features)


def shared_mlp(channels: list[int], dims: int = 2) -> nn.Sequential:
    """1x1 conv + BN + ReLU for each consecutive pair of ``channels``."""
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [conv(c_in, c_out, 1, bias=False), norm(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """Sample ``num_points`` centres by FPS, group ``num_neighbours`` within ``radius``, MLP, max-pool.

    ``normalize_xyz`` divides the neighbours' offsets by the radius (VoteNet's setting).
    ``fps_backend``: the sampling's backend (:data:`mtc.ops.FPS_BACKENDS`); every choice gives the
    same centres, ``"cuda_graph"`` at fewer kernel launches on a GPU.
    """

    def __init__(self, num_points: int, radius: float, num_neighbours: int, mlp: list[int],
                 use_xyz: bool = True, normalize_xyz: bool = True, fps_backend: FPSBackend = "auto"):
        super().__init__()
        if fps_backend not in FPS_BACKENDS:
            raise ValueError(f"fps_backend must be one of {FPS_BACKENDS}, got {fps_backend!r}")
        # Refused here rather than by the first forward's convolution ("Kernel size can't be greater
        # than actual input size"), which names neither the setting nor the layer.
        if int(num_points) < 1 or int(num_neighbours) < 1 or not radius > 0:
            raise ValueError(f"a set abstraction needs num_points >= 1, num_neighbours >= 1 and radius > 0, got "
                             f"{num_points}, {num_neighbours} and {radius} (VoteNet's backbone num_points / "
                             "num_neighbours / radii, or its proposal head's num_proposals / num_neighbours / radius)")
        self.fps_backend = fps_backend
        self.num_points = num_points
        self.radius = radius
        self.num_neighbours = num_neighbours
        self.use_xyz = use_xyz
        self.normalize_xyz = normalize_xyz
        in_channels = mlp[0] + (3 if use_xyz else 0)
        self.mlp = shared_mlp([in_channels] + list(mlp[1:]))
        self.out_channels = mlp[-1]

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None,
                centre_indices: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if centre_indices is None:
            centre_indices = furthest_point_sample(xyz.detach(), self.num_points, backend=self.fps_backend)
        centres = gather_points(xyz, centre_indices)
        neighbours = ball_query(xyz.detach(), centres.detach(), self.radius, self.num_neighbours)
        offsets = group_points(xyz, neighbours) - centres[:, :, None, :]
        if self.normalize_xyz:
            offsets = offsets / self.radius
        parts = []
        if self.use_xyz:
            parts.append(offsets)
        if features is not None:
            parts.append(group_points(features, neighbours))
        grouped = torch.cat(parts, -1).permute(0, 3, 1, 2)  # (B, C, S, k)
        pooled = self.mlp(grouped).amax(-1)  # (B, C', S)
        return centres, pooled.transpose(1, 2).contiguous(), centre_indices


class FeaturePropagation(nn.Module):
    """Interpolate features from ``known`` to ``unknown`` points (3-NN, inverse distance), concat, MLP."""

    def __init__(self, mlp: list[int]):
        super().__init__()
        self.mlp = shared_mlp(list(mlp), dims=1)
        self.out_channels = mlp[-1]

    def forward(self, unknown_xyz: torch.Tensor, known_xyz: torch.Tensor, unknown_features: torch.Tensor | None,
                known_features: torch.Tensor) -> torch.Tensor:
        interpolated = interpolate_features(unknown_xyz.detach(), known_xyz.detach(), known_features)
        if unknown_features is not None:
            interpolated = torch.cat([interpolated, unknown_features], -1)
        return self.mlp(interpolated.transpose(1, 2)).transpose(1, 2).contiguous()


# How the point MLPs' convs start: PyTorch's default (kaiming_uniform with a = sqrt(5)), or VoteNet's
# SharedMLP init, Kaiming-normal with the ReLU gain, 2.45x larger. BN follows every such conv, so the
# forward is the same either way; AdamW's steps are of a size, so the scale sets how fast the weights'
# directions move.
CONV_INITS = ("pytorch", "kaiming")


def init_point_mlps(module: nn.Module, conv_init: str) -> None:
    """Re-initialise the convs of every SetAbstraction / FeaturePropagation MLP in ``module`` by
    ``conv_init`` (:data:`CONV_INITS`); ``"pytorch"`` leaves them, drawing no random number."""
    if conv_init not in CONV_INITS:
        raise ValueError(f"conv_init must be one of {CONV_INITS}, got {conv_init!r}")
    if conv_init == "pytorch":
        return
    for part in module.modules():
        if isinstance(part, (SetAbstraction, FeaturePropagation)):
            for layer in part.mlp:
                if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
                    nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")


@dataclass
class BackboneOutput:
    seed_xyz: torch.Tensor        # (B, S, 3)
    seed_features: torch.Tensor   # (B, S, C)
    seed_indices: torch.Tensor    # (B, S) indices into the input points


class PointNet2Backbone(nn.Module):
    """VoteNet's SUN RGB-D backbone: 4 set abstractions and 2 feature propagations.

    Defaults are VoteNet's: 2048/1024/512/256 points, radii 0.2/0.4/0.8/1.2, 64/32/16/16
    neighbours; the seeds are the 1024 points of the second level with 256-d features.
    ``input_feature_dim`` counts the channels after xyz (1 for height, + C when painted).
    ``fps_backend`` is every level's sampling backend (see :class:`SetAbstraction`).
    """

    def __init__(self, input_feature_dim: int = 1,
                 num_points: tuple[int, ...] = (2048, 1024, 512, 256),
                 radii: tuple[float, ...] = (0.2, 0.4, 0.8, 1.2),
                 num_neighbours: tuple[int, ...] = (64, 32, 16, 16),
                 sa_mlps: tuple[tuple[int, ...], ...] = ((64, 64, 128), (128, 128, 256), (128, 128, 256),
                                                         (128, 128, 256)),
                 fp_mlps: tuple[tuple[int, ...], ...] = ((256, 256), (256, 256)),
                 fps_backend: FPSBackend = "auto"):
        super().__init__()
        if not (len(num_points) == len(radii) == len(num_neighbours) == len(sa_mlps) == 4):
            raise ValueError("the backbone has 4 set-abstraction levels: give 4 num_points, radii, "
                             "num_neighbours and sa_mlps")
        if len(fp_mlps) != 2:
            raise ValueError("the backbone has 2 feature-propagation levels: give 2 fp_mlps")
        self.input_feature_dim = int(input_feature_dim)
        levels = []
        channels = self.input_feature_dim
        for points, radius, neighbours, mlp in zip(num_points, radii, num_neighbours, sa_mlps):
            levels.append(SetAbstraction(points, radius, neighbours, [channels, *mlp], fps_backend=fps_backend))
            channels = mlp[-1]
        self.set_abstractions = nn.ModuleList(levels)
        sa_channels = [level.out_channels for level in levels]
        fp1 = FeaturePropagation([sa_channels[3] + sa_channels[2], *fp_mlps[0]])
        fp2 = FeaturePropagation([fp_mlps[0][-1] + sa_channels[1], *fp_mlps[1]])
        self.feature_propagations = nn.ModuleList([fp1, fp2])
        self.out_channels = fp_mlps[1][-1]

    def forward(self, points: torch.Tensor) -> BackboneOutput:
        if points.shape[-1] != 3 + self.input_feature_dim:
            raise ValueError(f"points have {points.shape[-1]} channels but the backbone expects "
                             f"3 + {self.input_feature_dim} (xyz + features)")
        xyz = points[..., :3].contiguous()
        features = points[..., 3:].contiguous() if self.input_feature_dim else None
        level_xyz, level_features, level_indices = [xyz], [features], []
        for level in self.set_abstractions:
            xyz, features, indices = level(xyz, features)
            level_xyz.append(xyz)
            level_features.append(features)
            level_indices.append(indices)
        fp1 = self.feature_propagations[0](level_xyz[3], level_xyz[4], level_features[3], level_features[4])
        fp2 = self.feature_propagations[1](level_xyz[2], level_xyz[3], level_features[2], fp1)
        # Seeds are the level-2 points; map their indices back to the input cloud.
        seed_indices = torch.gather(level_indices[0], 1, level_indices[1])
        return BackboneOutput(seed_xyz=level_xyz[2], seed_features=fp2, seed_indices=seed_indices)

"""Point-cloud operations of PointNet++ without compiled extensions.

Furthest point sampling, ball query, gather / group and three-nearest-neighbour interpolation,
with the semantics of the reference CUDA kernels (VoteNet ``pointnet2``, MMCV) and no CUDA/C++
build step: a vectorised torch path for GPU tensors and numba kernels for CPU tensors, chosen by
device (``backend="auto"``) and equal index for index; furthest point sampling can also replay
its torch path as CUDA graphs (``backend="cuda_graph"``). Channels last throughout: coordinates
``(B, N, 3)``, features ``(B, N, C)``. Every op also takes numpy arrays (answering in numpy).
"""

from .grouping import ball_query, gather_points, group_points
from .interpolate import interpolate_features, three_interpolate, three_nn
from .sampling import BACKENDS, FPS_BACKENDS, Backend, FPSBackend, furthest_point_sample

__all__ = [
    "BACKENDS", "FPS_BACKENDS", "Backend", "FPSBackend", "ball_query", "furthest_point_sample", "gather_points",
    "group_points", "interpolate_features", "three_interpolate", "three_nn",
]

"""mtc.ops: both backends against naive loops, analytic cases, edge cases, errors and gradients.

The naive references below are written independently of mtc.ops with plain Python loops over
numpy scalars of the input dtype, so that a float32 distance is rounded exactly as the kernels
round it and boundary cases (ties, ``d2 == radius**2``) are compared exactly, not approximately.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.ops import (
    ball_query,
    furthest_point_sample,
    gather_points,
    group_points,
    interpolate_features,
    three_interpolate,
    three_nn,
)
from mtc.ops import _cpu_kernels, grouping, interpolate
from mtc.ops.sampling import resolve_backend

BACKENDS = ("numba", "torch")
FAST = settings(max_examples=40, deadline=None)


# ------------------------------------------------------------------------------------------
# Naive references
# ------------------------------------------------------------------------------------------

def squared_distance(a, b):
    """The reference kernels' expression, in the dtype of the numpy scalars given."""
    dx, dy, dz = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return dx * dx + dy * dy + dz * dz


def naive_fps(points: np.ndarray, num_samples: int) -> list[int]:
    temp = [points.dtype.type(1e10)] * len(points)
    picks = [0]
    while len(picks) < num_samples:
        last = points[picks[-1]]
        best, best_index = -1.0, 0
        for k in range(len(points)):
            temp[k] = min(temp[k], squared_distance(points[k], last))
            if temp[k] > best:
                best, best_index = temp[k], k
        picks.append(best_index)
    return picks[:num_samples]


def naive_ball_query(points: np.ndarray, centres: np.ndarray, radius: float, k: int) -> list[list[int]]:
    radius2 = points.dtype.type(points.dtype.type(radius) * points.dtype.type(radius))
    rows = []
    for centre in centres:
        hits = [i for i in range(len(points)) if squared_distance(centre, points[i]) < radius2][:k]
        rows.append(hits + [hits[0]] * (k - len(hits)) if hits else [0] * k)
    return rows


def naive_three_nn(unknown: np.ndarray, known: np.ndarray):
    dists, idxs = [], []
    for point in unknown:
        ranked = sorted((float(squared_distance(point, known[i])), i) for i in range(len(known)))[:3]
        ranked += [(np.inf, 0)] * (3 - len(ranked))
        dists.append([np.sqrt(d) for d, _ in ranked])
        idxs.append([i for _, i in ranked])
    return np.array(dists), np.array(idxs)


@st.composite
def clouds(draw, max_points: int = 40, min_points: int = 1):
    """(B, N, 3) clouds: either on a coarse integer grid (duplicates and exact ties) or random."""
    batch = draw(st.integers(1, 2))
    n = draw(st.integers(min_points, max_points))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    if draw(st.booleans()):
        points = rng.integers(0, 4, size=(batch, n, 3)) * 0.5
    else:
        points = rng.uniform(-2, 2, size=(batch, n, 3))
    return points.astype(dtype)


def as_tensor(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array))


def brute_fps(points: np.ndarray, num_samples: int) -> np.ndarray:
    """The compiled reference loop (no pruning), cloud by cloud: a reference at larger sizes."""
    out = np.zeros((len(points), num_samples), dtype=np.int64)
    for b in range(len(points)):
        _cpu_kernels.fps_cloud_brute(points[b], out[b])
    return out


# ------------------------------------------------------------------------------------------
# Furthest point sampling
# ------------------------------------------------------------------------------------------

@FAST
@given(points=clouds(), fraction=st.floats(0.0, 1.0))
def test_fps_matches_naive_loop_on_both_backends(points, fraction):
    num_samples = int(round(fraction * points.shape[1]))
    expected = np.array([naive_fps(cloud, num_samples) for cloud in points]).reshape(len(points), num_samples)
    for backend in BACKENDS:
        got = furthest_point_sample(as_tensor(points), num_samples, backend=backend)
        assert got.dtype == torch.int64
        np.testing.assert_array_equal(got.numpy(), expected, err_msg=backend)


def test_fps_on_a_line_is_the_known_sequence_with_lowest_index_on_ties():
    # 0 first, then the far end 4, then the middle 2; 1 and 3 then tie at distance 1 -> 1 first.
    line = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]]])
    for backend in BACKENDS:
        assert furthest_point_sample(line, 5, backend=backend).tolist() == [[0, 4, 2, 1, 3]]


def test_fps_with_duplicates_picks_every_distinct_point_before_repeating_index_zero():
    distinct = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], dtype=np.float32)
    points = np.concatenate([distinct, distinct, distinct[::-1]])[None]  # 12 points, 4 distinct
    for backend in BACKENDS:
        picks = furthest_point_sample(points, 12, backend=backend)[0]
        assert len({tuple(points[0, i]) for i in picks[:4]}) == 4
        assert (picks[4:] == 0).all()  # all minima are 0: the lowest index, 0, repeats


def test_fps_edge_sizes_and_input_forms():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(3, 50, 3)).astype(np.float32)
    for backend in BACKENDS:
        full = furthest_point_sample(points, 50, backend=backend)
        assert isinstance(full, np.ndarray)  # numpy in, numpy out
        assert all(sorted(row) == list(range(50)) for row in full.tolist())  # S == N: a permutation
        assert furthest_point_sample(points[:, :1], 1, backend=backend).tolist() == [[0]] * 3  # N == 1
        assert furthest_point_sample(points, 0, backend=backend).shape == (3, 0)
        # non-contiguous (every other point of a channels-first buffer) equals its contiguous copy
        strided = torch.from_numpy(np.ascontiguousarray(points.transpose(0, 2, 1))).transpose(1, 2)[:, ::2]
        assert not strided.is_contiguous()
        np.testing.assert_array_equal(furthest_point_sample(strided, 20, backend=backend).numpy(),
                                      furthest_point_sample(strided.contiguous(), 20, backend=backend).numpy())
        # half precision is computed in float32
        half = torch.from_numpy(points).half()
        np.testing.assert_array_equal(furthest_point_sample(half, 10, backend=backend).numpy(),
                                      furthest_point_sample(half.float(), 10, backend=backend).numpy())


def test_fps_on_a_real_scene_agrees_between_backends_and_with_the_brute_force_kernel(sunrgbd_mini):
    from mtc.data.sunrgbd import SUNRGBDReader

    cloud = SUNRGBDReader(sunrgbd_mini).read_scene("1").points[:, :3]
    points = cloud[np.random.default_rng(0).choice(len(cloud), 3000, replace=False)][None]
    points = np.ascontiguousarray(points, dtype=np.float32)
    fast = furthest_point_sample(points, 512, backend="numba")
    np.testing.assert_array_equal(fast, furthest_point_sample(points, 512, backend="torch"))
    np.testing.assert_array_equal(fast, brute_fps(points, 512))


@pytest.mark.parametrize("leaf_size", [1, 2, 7, 1000])
def test_fps_leaf_size_does_not_change_the_answer(leaf_size):
    rng = np.random.default_rng(2)
    uniform = rng.uniform(0, 3, size=(2, 300, 3)).astype(np.float32)
    # a coarse integer grid: duplicates and exact ties between leaves (lowest index must win)
    grid = (rng.integers(0, 5, size=(2, 300, 3)) * 0.5).astype(np.float32)
    for points in (uniform, grid):
        out = np.zeros((2, 300), dtype=np.int64)
        for b in range(2):
            _cpu_kernels.fps_cloud(points[b], leaf_size, out[b])
        np.testing.assert_array_equal(out, brute_fps(points, 300))
    np.testing.assert_array_equal(out[0, :60], naive_fps(grid[0], 60))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="backend 'cuda_graph' needs a CUDA device")
def test_fps_cuda_graph_replays_the_torch_paths_indices():
    from mtc.ops import cuda_graphs

    cuda_graphs.clear_graphs()
    rng = np.random.default_rng(3)
    clouds = [torch.from_numpy(rng.uniform(0, 4, size=(2, n, 3)).astype(np.float32)).cuda() for n in (100, 2048)]
    for xyz in clouds:
        expected = furthest_point_sample(xyz, 64, backend="torch")
        first = furthest_point_sample(xyz, 64, backend="cuda_graph")
        again = furthest_point_sample(xyz * 2, 64, backend="cuda_graph")  # same shape: the graph is reused
        assert torch.equal(first, expected)
        assert torch.equal(again, furthest_point_sample(xyz * 2, 64, backend="torch"))
        assert first.data_ptr() != again.data_ptr()  # a copy, not the graph's output buffer
    assert len(cuda_graphs._GRAPHS) == 2
    # captured inside inference mode (Lightning's validation), then used where autograd records
    xyz = clouds[0].clone()
    with torch.inference_mode():
        furthest_point_sample(xyz[:1], 16, backend="cuda_graph")
    features = torch.ones(1, 100, 4, device="cuda", requires_grad=True)
    picks = furthest_point_sample(xyz[:1], 16, backend="cuda_graph")
    gather_points(features, picks).sum().backward()
    assert float(features.grad.sum()) == 16 * 4
    cuda_graphs.clear_graphs()


def test_fps_rejects_bad_input_naming_it():
    good = torch.zeros(1, 5, 3)
    with pytest.raises(ValueError, match="xyz must have shape"):
        furthest_point_sample(torch.zeros(1, 5, 2), 2)
    with pytest.raises(ValueError, match="xyz must have shape"):
        furthest_point_sample(torch.zeros(5, 3), 2)
    with pytest.raises(ValueError, match="xyz contains NaN"):
        furthest_point_sample(torch.tensor([[[0.0, float("nan"), 0.0]]]), 1)
    with pytest.raises(ValueError, match="squared distances overflow"):
        furthest_point_sample(torch.tensor([[[0.0, 1e19, 0.0]]]), 1)
    with pytest.raises(ValueError, match="xyz must be floating"):
        furthest_point_sample(torch.zeros(1, 5, 3, dtype=torch.int64), 2)
    with pytest.raises(ValueError, match="num_samples .6. exceeds"):
        furthest_point_sample(good, 6)
    with pytest.raises(ValueError, match="num_samples must be an integer"):
        furthest_point_sample(good, 2.0)
    with pytest.raises(ValueError, match="num_samples must be an integer >= 0"):
        furthest_point_sample(good, -1)
    with pytest.raises(ValueError, match="xyz has no points"):
        furthest_point_sample(torch.zeros(1, 0, 3), 0)
    with pytest.raises(ValueError, match="backend must be one of"):
        furthest_point_sample(good, 2, backend="cuda")
    with pytest.raises(ValueError, match="backend 'numba' needs CPU tensors"):
        resolve_backend("numba", torch.device("cuda"), "furthest_point_sample")
    with pytest.raises(ValueError, match="backend 'cuda_graph' needs CUDA tensors, got tensors on cpu"):
        furthest_point_sample(good, 2, backend="cuda_graph")
    with pytest.raises(ValueError, match="backend must be one of"):  # a sampling-only backend
        ball_query(good, good[:, :2], 0.2, 4, backend="cuda_graph")
    assert resolve_backend("auto", torch.device("cuda"), "op") == "torch"
    assert resolve_backend("auto", torch.device("cpu"), "op") == "numba"


def test_cpu_ops_give_the_same_answer_on_one_thread_and_from_concurrent_python_threads():
    rng = np.random.default_rng(10)
    points = torch.from_numpy(rng.uniform(0, 2, size=(3, 400, 3)).astype(np.float32))
    expected = (furthest_point_sample(points, 64), ball_query(points, points[:, :50], 0.3, 16))
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert torch.equal(furthest_point_sample(points, 64), expected[0])
        assert torch.equal(ball_query(points, points[:, :50], 0.3, 16), expected[1])
    finally:
        torch.set_num_threads(previous)
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda _: (furthest_point_sample(points, 64),
                                           ball_query(points, points[:, :50], 0.3, 16)), range(8)))
    assert all(torch.equal(a, expected[0]) and torch.equal(b, expected[1]) for a, b in results)


def _sample_in_child(points: np.ndarray) -> np.ndarray:
    return furthest_point_sample(points, 16)


def test_cpu_ops_work_in_a_forked_child_after_the_parent_used_its_thread_pool():
    # a data-loader worker forked from a process whose pool threads exist only in the parent
    points = np.random.default_rng(11).uniform(size=(4, 200, 3)).astype(np.float32)
    expected = furthest_point_sample(points, 16)
    with multiprocessing.get_context("fork").Pool(1) as pool:
        np.testing.assert_array_equal(pool.apply_async(_sample_in_child, (points,)).get(timeout=120), expected)


# ------------------------------------------------------------------------------------------
# Ball query
# ------------------------------------------------------------------------------------------

@FAST
@given(points=clouds(), centres=clouds(max_points=12),
       radius=st.sampled_from([0.3, 0.5, 1.0, 1.2, 2.0]), k=st.integers(1, 10))
def test_ball_query_matches_naive_loop_on_both_backends(points, centres, radius, k):
    centres = centres[:1].repeat(len(points), 0).astype(points.dtype)  # same batch size as points
    # integer-grid clouds put points at exactly the radius: the strict '<' is tested exactly
    expected = np.array([naive_ball_query(p, c, radius, k) for p, c in zip(points, centres)])
    for backend in BACKENDS:
        got = ball_query(as_tensor(points), as_tensor(centres), radius, k, backend=backend)
        assert got.dtype == torch.int64 and got.shape == expected.shape
        np.testing.assert_array_equal(got.numpy(), expected, err_msg=backend)


def test_ball_query_analytic_cases():
    line = torch.tensor([[[float(i), 0.0, 0.0] for i in range(10)]])
    for backend in BACKENDS:
        # d2 < 2.5^2 from x = 0: indices 0, 1, 2, padded with the first hit
        assert ball_query(line, line[:, :1], 2.5, 4, backend=backend).tolist() == [[[0, 1, 2, 0]]]
        # exactly at the radius is outside (strict <): from x = 5, radius 1 gives only 5
        assert ball_query(line, line[:, 5:6], 1.0, 3, backend=backend).tolist() == [[[5, 5, 5]]]
        # index order, not distance order: from x = 9 with radius 10 the first 3 are 0, 1, 2
        assert ball_query(line, line[:, 9:10], 10.0, 3, backend=backend).tolist() == [[[0, 1, 2]]]
        # no neighbour at all: zeros, as the reference's zero-initialised output
        far = torch.tensor([[[100.0, 0.0, 0.0], [-1e6, 5e5, 0.0]]])
        assert ball_query(line, far, 1.0, 3, backend=backend).tolist() == [[[0, 0, 0], [0, 0, 0]]]
        # k larger than N: every point once, then the first hit
        assert ball_query(line[:, :3], line[:, 1:2], 5.0, 5, backend=backend).tolist() == [[[0, 1, 2, 0, 0]]]
        # N == 1
        assert ball_query(line[:, :1], line[:, :2], 0.5, 2, backend=backend).tolist() == [[[0, 0], [0, 0]]]


def test_ball_query_duplicates_float64_and_non_contiguous_input():
    rng = np.random.default_rng(3)
    base = rng.uniform(0, 1, size=(2, 40, 3))
    points = np.concatenate([base, base], axis=1)  # every point twice
    strided = torch.from_numpy(np.ascontiguousarray(points.transpose(0, 2, 1))).transpose(1, 2)
    centres = strided[:, ::7]
    assert not strided.is_contiguous() and not centres.is_contiguous()
    expected = np.array([naive_ball_query(p, c, 0.4, 8) for p, c in zip(points, centres.numpy())])
    for backend in BACKENDS:
        got = ball_query(strided, centres, 0.4, 8, backend=backend)
        np.testing.assert_array_equal(got.numpy(), expected)


def test_ball_query_on_a_real_scene_against_a_vectorised_reference(sunrgbd_mini):
    from mtc.data.sunrgbd import SUNRGBDReader

    rng = np.random.default_rng(4)
    reader = SUNRGBDReader(sunrgbd_mini)
    clouds_ = [reader.read_scene(s).points[:, :3] for s in ("1", "2")]
    points = np.stack([c[rng.choice(len(c), 5000, replace=False)] for c in clouds_]).astype(np.float32)
    centres = points[:, rng.choice(5000, 300, replace=False)]
    radius, k = 0.2, 32
    radius2 = np.float32(np.float32(radius) * np.float32(radius))
    expected = np.zeros((2, 300, k), dtype=np.int64)
    for b in range(2):
        for s in range(300):
            diff = centres[b, s] - points[b]
            d2 = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
            hits = np.flatnonzero(d2 < radius2)[:k]
            expected[b, s] = np.concatenate([hits, np.full(k - len(hits), hits[0])])
    for backend in BACKENDS:
        np.testing.assert_array_equal(ball_query(points, centres, radius, k, backend=backend), expected)
    brute = np.zeros_like(expected)
    for b in range(2):
        _cpu_kernels.ball_query_centres_brute(points[b], centres[b], radius2, brute[b])
    np.testing.assert_array_equal(brute, expected)


def test_ball_query_small_radius_over_a_huge_extent_caps_the_grid():
    # 1e9 cells at the requested size: the grid coarsens, the answer must not change
    rng = np.random.default_rng(5)
    points = rng.uniform(0, 1000, size=(1, 400, 3)).astype(np.float32)
    points[0, 200:] = points[0, :200] + rng.uniform(-0.005, 0.005, size=(200, 3)).astype(np.float32)
    centres = points[:, 190:230]
    expected = np.array([naive_ball_query(points[0], centres[0], 0.01, 4)])
    for backend in BACKENDS:
        np.testing.assert_array_equal(ball_query(points, centres, 0.01, 4, backend=backend), expected)


def test_ball_query_torch_chunks_do_not_change_the_answer(monkeypatch):
    rng = np.random.default_rng(6)
    points = torch.from_numpy(rng.uniform(0, 1, size=(2, 100, 3)).astype(np.float32))
    centres = points[:, :37]
    expected = ball_query(points, centres, 0.3, 6, backend="numba")
    monkeypatch.setattr(grouping, "_TORCH_CHUNK_ELEMENTS", 2 * 100 * 5)  # 5 centres a chunk
    assert torch.equal(ball_query(points, centres, 0.3, 6, backend="torch"), expected)


def test_ball_query_rejects_bad_input_naming_it():
    xyz, centres = torch.zeros(2, 5, 3), torch.zeros(2, 3, 3)
    with pytest.raises(ValueError, match="centers must have shape"):
        ball_query(xyz, torch.zeros(2, 3), 0.1, 4)
    with pytest.raises(ValueError, match="xyz must have shape"):
        ball_query(torch.zeros(2, 5, 4), centres, 0.1, 4)
    with pytest.raises(ValueError, match="different batch sizes"):
        ball_query(xyz, torch.zeros(1, 3, 3), 0.1, 4)
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        ball_query(xyz, centres, 0.0, 4)
    with pytest.raises(ValueError, match="radius must be a finite number > 0"):
        ball_query(xyz, centres, float("nan"), 4)
    with pytest.raises(ValueError, match="k must be an integer >= 1"):
        ball_query(xyz, centres, 0.1, 0)
    with pytest.raises(ValueError, match="centers contains NaN"):
        ball_query(xyz, torch.full((2, 3, 3), float("inf")), 0.1, 4)


# ------------------------------------------------------------------------------------------
# Gather / group
# ------------------------------------------------------------------------------------------

def test_gather_and_group_pick_the_indexed_rows():
    rng = np.random.default_rng(7)
    features = torch.from_numpy(rng.normal(size=(2, 10, 4)))
    idx = torch.from_numpy(rng.integers(0, 10, size=(2, 6, 3)))
    grouped = group_points(features, idx)
    gathered = gather_points(features, idx[..., 0])
    assert grouped.shape == (2, 6, 3, 4) and gathered.shape == (2, 6, 4)
    for b in range(2):
        for s in range(6):
            assert torch.equal(gathered[b, s], features[b, idx[b, s, 0]])
            for j in range(3):
                assert torch.equal(grouped[b, s, j], features[b, idx[b, s, j]])
    # int32 indices and numpy in -> numpy out
    assert np.array_equal(gather_points(features.numpy(), idx[..., 0].int().numpy()), gathered.numpy())


def test_gather_and_group_pass_gradients_to_features():
    torch.manual_seed(0)
    features = torch.randn(2, 7, 3, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 7, (2, 5, 4))
    idx[0, 0] = 2  # repeats: their gradients must add up
    assert torch.autograd.gradcheck(lambda f: group_points(f, idx), (features,))
    assert torch.autograd.gradcheck(lambda f: gather_points(f, idx[..., 0]), (features,))
    group_points(features, idx).sum().backward()
    counts = torch.zeros(2, 7, dtype=torch.float64)
    counts.scatter_add_(1, idx.reshape(2, -1), torch.ones(2, 20, dtype=torch.float64))
    assert torch.equal(features.grad, counts[..., None].expand(-1, -1, 3))


def test_gather_and_group_reject_bad_input_naming_it():
    features = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match=r"idx holds indices in \[0, 5\]"):
        gather_points(features, torch.tensor([[0, 5], [1, 2]]))
    with pytest.raises(ValueError, match=r"idx holds indices in \[-1, 2\]"):
        group_points(features, torch.tensor([[[0, -1]], [[1, 2]]]))
    with pytest.raises(ValueError, match="idx must hold integer indices"):
        gather_points(features, torch.zeros(2, 3))
    with pytest.raises(ValueError, match=r"idx must have shape \(B, S, k\)"):
        group_points(features, torch.zeros(2, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="features must have shape"):
        gather_points(torch.zeros(5, 3), torch.zeros(2, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="different batch sizes"):
        gather_points(features, torch.zeros(3, 2, dtype=torch.int64))


# ------------------------------------------------------------------------------------------
# Three nearest neighbours and interpolation
# ------------------------------------------------------------------------------------------

@FAST
@given(known=clouds(max_points=20), unknown=clouds(max_points=15))
def test_three_nn_matches_naive_loop_on_both_backends(known, unknown):
    unknown = unknown[:1].repeat(len(known), 0).astype(known.dtype)
    expected = [naive_three_nn(u, k) for u, k in zip(unknown, known)]
    for backend in BACKENDS:
        dist, idx = three_nn(as_tensor(unknown), as_tensor(known), backend=backend)
        assert idx.dtype == torch.int64 and dist.dtype == as_tensor(known).dtype
        np.testing.assert_array_equal(idx.numpy(), np.stack([i for _, i in expected]), err_msg=backend)
        np.testing.assert_allclose(dist.numpy(), np.stack([d for d, _ in expected]), rtol=1e-6, atol=0)


def test_three_nn_analytic_and_fewer_than_three_known():
    known = torch.tensor([[[0.0, 0, 0], [3, 0, 0], [0, 4, 0], [1, 0, 0]]])
    unknown = torch.tensor([[[0.0, 0, 0], [2, 0, 0]]])
    for backend in BACKENDS:
        dist, idx = three_nn(unknown, known, backend=backend)
        assert idx.tolist() == [[[0, 3, 1], [1, 3, 0]]]  # Euclidean distances, not squared:
        assert dist.tolist() == [[[0.0, 1.0, 3.0], [1.0, 1.0, 2.0]]]  # ties keep the lower index first
        dist, idx = three_nn(unknown, known[:, :2], backend=backend)
        assert idx.tolist() == [[[0, 1, 0], [1, 0, 0]]]
        assert torch.isinf(dist[..., 2]).all() and dist[0, 0, :2].tolist() == [0.0, 3.0]


def test_three_nn_torch_chunks_do_not_change_the_answer(monkeypatch):
    rng = np.random.default_rng(8)
    known = torch.from_numpy(rng.uniform(size=(2, 50, 3)))
    unknown = torch.from_numpy(rng.uniform(size=(2, 33, 3)))
    expected = three_nn(unknown, known, backend="numba")
    monkeypatch.setattr(interpolate, "_TORCH_CHUNK_ELEMENTS", 2 * 50 * 4)  # 4 points a chunk
    got = three_nn(unknown, known, backend="torch")
    assert torch.equal(got[0], expected[0]) and torch.equal(got[1], expected[1])


def test_three_interpolate_is_the_weighted_sum_and_passes_gradients():
    torch.manual_seed(1)
    features = torch.randn(2, 6, 5, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 6, (2, 4, 3))
    weight = torch.rand(2, 4, 3, dtype=torch.float64)
    out = three_interpolate(features, idx, weight)
    for b in range(2):
        for i in range(4):
            expected = sum(weight[b, i, j] * features[b, idx[b, i, j]] for j in range(3))
            torch.testing.assert_close(out[b, i], expected, rtol=0, atol=1e-12)
    assert torch.autograd.gradcheck(lambda f: three_interpolate(f, idx, weight), (features,))
    with pytest.raises(ValueError, match="weight must have the shape of idx"):
        three_interpolate(features, idx, weight[..., :2])
    with pytest.raises(ValueError, match=r"idx holds indices in"):
        three_interpolate(features, idx + 6, weight)


def test_interpolate_features_uses_normalised_inverse_distance_weights():
    rng = np.random.default_rng(9)
    known = rng.uniform(size=(2, 12, 3))
    unknown = rng.uniform(size=(2, 7, 3))
    features = rng.normal(size=(2, 12, 4))
    expected = np.zeros((2, 7, 4))
    for b in range(2):
        for i in range(7):
            d = np.linalg.norm(known[b] - unknown[b, i], axis=1)
            nearest = np.argsort(d, kind="stable")[:3]
            w = 1.0 / (d[nearest] + 1e-8)
            expected[b, i] = (w / w.sum()) @ features[b, nearest]
    for backend in BACKENDS:
        np.testing.assert_allclose(interpolate_features(unknown, known, features, backend=backend),
                                   expected, rtol=1e-10, atol=1e-12)
    # a single known point: every unknown point gets its feature (the padded slots weigh 0)
    single = interpolate_features(unknown, known[:, :1], features[:, :1])
    np.testing.assert_allclose(single, np.repeat(features[:, :1], 7, axis=1), rtol=1e-12)
    # gradients reach the known features
    tensor = torch.from_numpy(features).requires_grad_()
    assert torch.autograd.gradcheck(lambda f: interpolate_features(torch.from_numpy(unknown),
                                                                   torch.from_numpy(known), f), (tensor,))


def test_three_nn_and_interpolate_reject_bad_input_naming_it():
    with pytest.raises(ValueError, match="known has no points"):
        three_nn(torch.zeros(1, 4, 3), torch.zeros(1, 0, 3))
    with pytest.raises(ValueError, match="unknown must have shape"):
        three_nn(torch.zeros(1, 4), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="known contains NaN"):
        three_nn(torch.zeros(1, 4, 3), torch.full((1, 3, 3), float("nan")))
    with pytest.raises(ValueError, match="known_features must be"):
        interpolate_features(torch.zeros(1, 4, 3), torch.zeros(1, 3, 3), torch.zeros(1, 4, 8))

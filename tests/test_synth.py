"""Tests of the procedural synthetic SUN RGB-D generator (mtc.data.synth).

Scenes are tiny (60x80 or smaller) to keep the file fast. Independent references: a brute-force
ray caster (no culling, no linear-ray shortcut, no z-buffer), an exact polygon-intersection test
for the separating-axis code, the project's reader for the file format, and the geometry
module's projection for pixels.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.stats
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from mtc.data.classes import CLASS_NAMES, CLASS_TO_INDEX
from mtc.data.sunrgbd import SUNRGBDReader, parse_label_lines
from mtc.data.synth import (
    DISTRACTOR_NAMES,
    SHAPE_TWINS,
    SynthObject,
    generate_dataset,
    generate_scene,
    label_line,
    scene_rng,
)
from mtc.data.synth import writer as writer_module
from mtc.data.synth.appearance import STYLES
from mtc.data.synth.objects import PART_BUILDERS, WALL_PROBABILITY, build_parts, sample_size
from mtc.data.synth.render import cast_scene, cast_scene_reference, pixel_rays
from mtc.data.synth.rooms import CLEARANCE, bev_overlaps, part_boxes, sample_layout
from mtc.data.synth.scene import UNLABELLED
from mtc.data.synth.sensor import MIN_RANGE, SensorModel, measure_depth
from mtc.data.synth.writer import mat_bytes
from mtc.geometry import box_corners, depth_to_pixel, from_box_frame, pixel_to_depth, points_in_boxes, to_box_frame

H, W = 60, 80


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(scene_rng(2024, i), H, W) for i in range(6)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "sunrgbd_trainval"
    summary = generate_dataset(out, 4, 2, seed=5, height=H, width=W)
    return out, summary


# -- geometry of the renderer ------------------------------------------------------------------
def test_pixel_rays_are_the_geometry_modules_back_projection():
    layout = sample_layout(scene_rng(1, 1), H, W)
    rows, cols = np.mgrid[0:H, 0:W]
    uv = np.stack([cols.ravel(), rows.ravel()], -1).astype(np.float64)
    reference = pixel_to_depth(uv, np.ones(len(uv)), layout.calib.Rtilt, layout.calib.K).reshape(H, W, 3)
    rays = pixel_rays(layout.calib, H, W)
    np.testing.assert_allclose(rays, reference, atol=1e-6)
    back, depth = depth_to_pixel(rays.reshape(-1, 3).astype(np.float64) * 3.0, layout.calib.Rtilt, layout.calib.K)
    np.testing.assert_allclose(back, uv, atol=1e-3)
    np.testing.assert_allclose(depth, 3.0, rtol=1e-5)


@pytest.mark.parametrize("index", range(4))
def test_ray_cast_matches_brute_force(index):
    height, width = 40, 52
    layout = sample_layout(scene_rng(77, index), height, width)
    hits = cast_scene(layout, height, width)
    depth, part = cast_scene_reference(layout, height, width)
    np.testing.assert_allclose(hits.depth, depth, rtol=1e-4)
    # Parts can tie exactly where two touch; away from ties the ids must agree.
    differ = hits.part != part
    assert differ.mean() < 0.005, f"{differ.sum()} pixels see a different part"


def test_hit_points_lie_on_the_surface_they_report():
    layout = sample_layout(scene_rng(3, 9), H, W)
    hits = cast_scene(layout, H, W)
    points = (hits.rays * hits.depth[..., None]).reshape(-1, 3).astype(np.float64)
    boxes, owners = part_boxes(layout.objects)
    part = hits.part.ravel()
    on_part = part >= 0
    inside = points_in_boxes(points[on_part], boxes, eps=1e-4)
    assert inside[np.arange(on_part.sum()), part[on_part]].all()
    strictly = points_in_boxes(points[on_part], boxes, eps=-1e-3)
    assert not strictly[np.arange(on_part.sum()), part[on_part]].any(), "a hit lies inside its part, not on it"
    np.testing.assert_array_equal(hits.owner.ravel()[on_part], owners[part[on_part]])
    # Normals are unit, face the camera, and are perpendicular to the reported part face.
    normals = hits.normals().reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    assert ((normals * hits.rays.reshape(-1, 3)).sum(1) <= 1e-6).all()
    local = hits.local.reshape(-1, 3)[on_part]
    owner_boxes = np.stack([o.box for o in layout.objects])[owners[part[on_part]]]
    np.testing.assert_allclose(local, to_box_frame(points[on_part][:, None], owner_boxes)[:, 0], atol=1e-3)


# -- layout ------------------------------------------------------------------------------------
def _convex_polygons_intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Exact reference for (4, 2) convex CCW polygons: an edge crossing or a contained vertex."""
    def cross(o, p, q):
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])

    def inside(point, poly):
        return all(cross(poly[i], poly[(i + 1) % 4], point) >= 0 for i in range(4))

    for i in range(4):
        p1, p2 = a[i], a[(i + 1) % 4]
        for j in range(4):
            q1, q2 = b[j], b[(j + 1) % 4]
            d1, d2 = cross(q1, q2, p1), cross(q1, q2, p2)
            d3, d4 = cross(p1, p2, q1), cross(p1, p2, q2)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return True
    return inside(a[0], b) or inside(b[0], a)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-2, 2), min_size=2, max_size=2), st.lists(st.floats(0.1, 2), min_size=4, max_size=4),
       st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_bev_overlap_is_exact(offset, sizes, yaw_a, yaw_b):
    a = np.array([0.0, 0.0, 0.5, sizes[0], sizes[1], 1.0, yaw_a])
    b = np.array([offset[0], offset[1], 0.5, sizes[2], sizes[3], 1.0, yaw_b])
    corners_a, corners_b = box_corners(a)[:4, :2], box_corners(b)[:4, :2]
    # Stay clear of touching configurations, where the answer hinges on rounding.
    gaps = [abs(x) for x in (to_box_frame(box_corners(b)[:4], a)[:, :2] / a[3:5] * 2 - 1).ravel()]
    gaps += [abs(x) for x in (to_box_frame(box_corners(a)[:4], b)[:, :2] / b[3:5] * 2 - 1).ravel()]
    assume(min(gaps) > 1e-6)
    expected = _convex_polygons_intersect(corners_a, corners_b)
    assert bev_overlaps(a[None], b[None])[0, 0] == expected
    assert bev_overlaps(b[None], a[None])[0, 0] == expected


def test_bev_overlap_clearance_is_a_minimum_gap():
    a = np.array([[0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]])
    for gap in (0.01, 0.04, 0.06, 0.2):
        b = np.array([[1.0 + gap, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]])
        assert bev_overlaps(a, b, clearance=0.05)[0, 0] == (gap <= 0.05)


@pytest.mark.parametrize("seed", range(12))
def test_layout_objects_are_valid_and_do_not_interpenetrate(seed):
    layout = sample_layout(scene_rng(500, seed), H, W)
    boxes = np.stack([o.box for o in layout.objects])
    camera = to_box_frame(np.zeros((1, 3)), layout.room_box)[0]
    assert (np.abs(camera) < layout.room_box[3:6] / 2).all(), "the camera must be inside the room"
    assert sum(o.classname in CLASS_NAMES for o in layout.objects) >= 2
    # Standing on the floor, inside the room, clear of the camera.
    np.testing.assert_allclose(boxes[:, 2] - boxes[:, 5] / 2, layout.floor_z, atol=1e-9)
    room_local = to_box_frame(box_corners(boxes).reshape(-1, 3), layout.room_box)
    assert (np.abs(room_local[:, :2]) <= layout.room_box[3:5] / 2).all()
    assert not points_in_boxes(np.zeros((1, 3)), boxes, eps=0.3).any()
    overlaps = bev_overlaps(boxes, boxes, clearance=CLEARANCE)
    assert not (overlaps & ~np.eye(len(boxes), dtype=bool)).any()
    # Independent check: points filling each object's parts are in no other object's box.
    rng = np.random.default_rng(seed)
    for k, obj in enumerate(layout.objects):
        low, high = obj.part_bounds[:, :3], obj.part_bounds[:, 3:]
        pick = rng.integers(len(low), size=400)
        samples = from_box_frame(rng.uniform(low[pick], high[pick]), obj.box)
        inside = points_in_boxes(samples, boxes)
        assert inside[:, k].all()
        assert not np.delete(inside, k, axis=1).any(), f"{obj.classname} interpenetrates another object"


# -- shapes and appearance -----------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(PART_BUILDERS))
def test_parts_span_their_labelled_box_exactly(name):
    rng = np.random.default_rng(CLASS_TO_INDEX.get(name, 99))
    for _ in range(25):
        size = sample_size(name, rng)
        bounds, slots = build_parts(name, size, rng)
        low, high = bounds[:, :3], bounds[:, 3:]
        assert (high - low > 0).all(), f"{name} has an empty part"
        np.testing.assert_allclose(low.min(0), -size / 2, atol=1e-12)
        np.testing.assert_allclose(high.max(0), size / 2, atol=1e-12)
        assert len(bounds) >= 2 and set(slots) <= set(STYLES[name]) | {"main"}


def test_shape_twins_share_sizes_parts_and_placement_but_not_materials():
    for a, b in SHAPE_TWINS:
        for seed in range(20):
            size_a, size_b = sample_size(a, np.random.default_rng(seed)), sample_size(b, np.random.default_rng(seed))
            np.testing.assert_array_equal(size_a, size_b)
            parts_a = build_parts(a, size_a, np.random.default_rng(seed + 1))
            parts_b = build_parts(b, size_b, np.random.default_rng(seed + 1))
            np.testing.assert_array_equal(parts_a[0], parts_b[0])
        assert WALL_PROBABILITY[a] == WALL_PROBABILITY[b]
        # Sensor behaviour matches slot by slot; the base colours never coincide.
        assert {s: STYLES[a][s].reflective for s in STYLES[a]} == {s: STYLES[b][s].reflective for s in STYLES[b]}
        assert not set(STYLES[a]["main"].colours) & set(STYLES[b]["main"].colours)


def test_shape_twin_size_distributions_coincide_statistically():
    def draws(name, seed):
        rng = np.random.default_rng(seed)
        return np.array([sample_size(name, rng) for _ in range(1500)])

    for a, b in SHAPE_TWINS:
        sizes_a, sizes_b = draws(a, 1), draws(b, 2)
        for axis in range(3):
            assert scipy.stats.ks_2samp(sizes_a[:, axis], sizes_b[:, axis]).pvalue > 1e-3
    # The same test does separate two classes that are not twins.
    control = draws("table", 1), draws("chair", 2)
    assert min(scipy.stats.ks_2samp(control[0][:, k], control[1][:, k]).pvalue for k in range(3)) < 1e-6


def test_unknown_names_and_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match="sofa_bed"):
        sample_size("sofa_bed", np.random.default_rng(0))
    with pytest.raises(ValueError, match="sofa_bed"):
        build_parts("sofa_bed", np.ones(3), np.random.default_rng(0))
    with pytest.raises(ValueError, match="size"):
        build_parts("bed", np.array([1.0, -1.0, 1.0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="size"):
        build_parts("bed", np.array([1.0, np.nan, 1.0]), np.random.default_rng(0))


# -- scenes --------------------------------------------------------------------------------------
def test_scene_arrays_and_calibration(scenes):
    for scene in scenes:
        assert scene.image.shape == (H, W, 3) and scene.image.dtype == np.uint8
        assert scene.points.dtype == np.float32 and scene.points.shape[1] == 6
        assert np.isfinite(scene.points).all()
        assert (scene.points[:, 3:] >= 0).all() and (scene.points[:, 3:] <= 1).all()
        # One point per measured pixel; some pixels have no depth.
        assert len(scene.points) == (scene.depth > 0).sum() < H * W
        R = scene.calib.Rtilt
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert np.abs(R - np.eye(3)).max() > 1e-3
        assert (R @ [0.0, 1.0, 0.0])[2] < 0, "camera must look down"
        K = scene.calib.K
        assert K[0, 0] == pytest.approx(529.5 * W / 730, rel=0.04) and K[1, 1] == K[0, 0]
        assert abs(K[0, 2] - (W + 1) / 2) <= 0.03 * W and abs(K[1, 2] - (H + 1) / 2) <= 0.03 * H
        names = [o.classname for o in scene.objects]
        assert sum(n in CLASS_NAMES for n in names) >= 1
        assert set(names) <= set(CLASS_NAMES) | set(DISTRACTOR_NAMES)


def test_points_land_on_their_pixel_with_its_colour(scenes):
    for scene in scenes:
        uv, depth = scene.calib.depth_to_pixel(scene.points[:, :3].astype(np.float64))
        pixels = np.rint(uv).astype(int)
        assert np.abs(uv - pixels).max() < 0.01
        assert (pixels >= 0).all() and (pixels[:, 0] < W).all() and (pixels[:, 1] < H).all()
        cols, rows = pixels[:, 0], pixels[:, 1]
        np.testing.assert_allclose(depth, scene.depth[rows, cols], rtol=1e-4)
        np.testing.assert_allclose(scene.points[:, 3:] * 255, scene.image[rows, cols], atol=1e-3)
        # MATLAB's column-major pixel order, as in the real depth files.
        assert (np.diff(cols * H + rows) > 0).all()


def test_object_points_lie_inside_their_boxes(scenes):
    """The measured points too, without tolerance: the reader's 2D GT and vote targets test the
    labelled box as it is. A tight box lost a quarter of them to the depth noise (LABEL_SLACK)."""
    checked, inside, measured_points = 0, 0, 0
    for scene in scenes:
        hits = cast_scene(scene.layout, H, W)   # noise-free geometry of the same layout
        true_points = (hits.rays * hits.depth[..., None]).astype(np.float64)
        for k, obj in enumerate(scene.objects):
            mask = scene.instance == k
            assert points_in_boxes(true_points[mask], obj.box[None], eps=1e-3).all()
            measured = mask & (scene.depth > 0)
            noisy = (hits.rays[measured] * scene.depth[measured][:, None]).astype(np.float64)
            if len(noisy) >= 30:
                in_box = np.asarray(points_in_boxes(noisy, obj.box[None]))
                assert in_box.mean() > 0.8, (k, obj.classname)
                inside, measured_points, checked = inside + in_box.sum(), measured_points + len(noisy), checked + 1
            # The 2D box is the bounding rectangle of the object's visible pixels.
            rows, cols = np.nonzero(mask)
            np.testing.assert_array_equal(obj.box2d, [cols.min(), rows.min(), cols.max(), rows.max()])
        assert set(np.unique(scene.instance)) <= set(range(-1, len(scene.objects))) | {UNLABELLED}
    assert checked >= 6 and inside / measured_points > 0.95


def test_generate_scene_is_deterministic_and_seed_dependent():
    a, b = generate_scene(scene_rng(9, 4), H, W), generate_scene(scene_rng(9, 4), H, W)
    c = generate_scene(scene_rng(9, 5), H, W)
    assert a.jpeg == b.jpeg
    np.testing.assert_array_equal(a.points, b.points)
    assert [o.classname for o in a.objects] == [o.classname for o in b.objects]
    assert a.jpeg != c.jpeg
    # An int seed and the equivalent Generator agree.
    np.testing.assert_array_equal(generate_scene(3, H, W).points, generate_scene(np.random.default_rng(3), H, W).points)


def test_generate_scene_rejects_bad_arguments():
    with pytest.raises(ValueError, match="height"):
        generate_scene(0, 8, W)
    with pytest.raises(ValueError, match="width"):
        generate_scene(0, H, 20.5)
    with pytest.raises(ValueError, match="rng_or_seed"):
        generate_scene("seed", H, W)
    with pytest.raises(ValueError, match="non-negative"):
        generate_scene(-3, H, W)


# -- sensor ----------------------------------------------------------------------------------------
def test_depth_noise_grows_with_distance_and_holes_have_no_depth():
    sensor = SensorModel(noise_scale=1.0, max_range=5.0, blob_fraction=0.0, reflective_dropout=0.5,
                         grazing_cos=0.1, edge_dropout=0.0)
    shape = (200, 200)
    flat = np.ones(shape, dtype=bool)
    for distance in (1.0, 4.0):
        truth = np.full(shape, distance, dtype=np.float32)
        measured = measure_depth(truth, flat.astype(np.float32), ~flat, ~flat, sensor, np.random.default_rng(0))
        assert (measured > 0).all()
        assert np.std(measured - truth) == pytest.approx(sensor.sigma(distance), rel=0.05)
    assert sensor.sigma(4.0) > 5 * sensor.sigma(1.0)
    truth = np.full(shape, 2.0, dtype=np.float32)
    truth[:, :10], truth[:, 10:20] = MIN_RANGE / 2, 6.0                      # too near, too far
    no_return = np.zeros(shape, dtype=bool); no_return[:50] = True           # glass
    glossy = np.zeros(shape, dtype=bool); glossy[50:100] = True
    grazing = np.ones(shape, dtype=np.float32); grazing[100:110] = 0.05
    measured = measure_depth(truth, grazing, glossy, no_return, sensor, np.random.default_rng(1))
    assert (measured[:, :20] == 0).all() and (measured[:50] == 0).all() and (measured[100:110] == 0).all()
    assert 0.4 < (measured[50:100, 20:] == 0).mean() < 0.6
    assert (measured[110:, 20:] > 0).all()


# -- files -----------------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=3, max_size=3), st.lists(st.floats(0.05, 3), min_size=3, max_size=3),
       st.floats(-math.pi + 1e-3, math.pi - 1e-3), st.lists(st.integers(0, 500), min_size=4, max_size=4),
       st.sampled_from(CLASS_NAMES + DISTRACTOR_NAMES))
def test_label_line_is_the_exact_inverse_of_the_reader(centre, size, yaw, corners, name):
    box = np.array([*centre, *size, yaw])
    box2d = np.array([min(corners[0], corners[1]), min(corners[2], corners[3]),
                      max(corners[0], corners[1]), max(corners[2], corners[3])], dtype=np.float64)
    line = label_line(SynthObject(name, box, box2d))
    assert len(line.split()) == 13
    labels = parse_label_lines(line, "000001", Path("label.txt"))
    if name in DISTRACTOR_NAMES:
        assert labels.skipped_names == {name: 1} and len(labels.boxes) == 0
        return
    np.testing.assert_allclose(labels.boxes[0, :6], box[:6], atol=2e-6)
    assert abs(math.remainder(labels.boxes[0, 6] - yaw, 2 * math.pi)) < 5e-6
    np.testing.assert_array_equal(labels.boxes_2d[0], box2d)
    assert labels.labels[0] == CLASS_TO_INDEX[name]


def test_dataset_layout_is_complete(dataset):
    out, summary = dataset
    ids = [f"{i:06d}" for i in range(1, 7)]
    assert (out / "train_data_idx.txt").read_text().split() == ["1", "2", "3", "4"]
    assert (out / "val_data_idx.txt").read_text().split() == ["5", "6"]
    for folder, ext in (("image", "jpg"), ("depth", "mat"), ("calib", "txt"), ("label", "txt"), ("label_v1", "txt")):
        assert sorted(p.stem for p in (out / folder).glob(f"*.{ext}")) == ids, folder
    for scene_id in ids:
        text = (out / "label" / f"{scene_id}.txt").read_text()
        assert text == (out / "label_v1" / f"{scene_id}.txt").read_text()
        for line in text.splitlines():
            fields = line.split()
            assert len(fields) == 13 and fields[0] in CLASS_NAMES + DISTRACTOR_NAMES
            [float(v) for v in fields[1:]]
        content = scipy.io.loadmat(out / "depth" / f"{scene_id}.mat")
        assert content["instance"].dtype == np.float32 and content["instance"].shape[1] == 6
    assert summary["num_train"] == 4 and summary["num_val"] == 2
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temporary folders left behind"


def test_dataset_reads_back_through_the_project_reader(dataset):
    out, summary = dataset
    reader = SUNRGBDReader(out, use_cache=False)
    distractors = 0
    for i in range(1, 7):
        # Scenes 1-4 are the training split, 5-6 the validation split's first and second.
        scene = generate_scene(scene_rng(5, i) if i <= 4 else scene_rng(5, i - 4, "val"), H, W)
        read = reader.read_scene(i)
        np.testing.assert_array_equal(read.image, scene.image)
        np.testing.assert_array_equal(read.points, scene.points)
        np.testing.assert_allclose(read.calib.Rtilt, scene.calib.Rtilt, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(read.calib.K, scene.calib.K, rtol=1e-9)
        evaluated = [o for o in scene.objects if o.classname in CLASS_NAMES]
        distractors += len(scene.objects) - len(evaluated)
        assert sum(read.skipped_names.values()) == len(scene.objects) - len(evaluated)
        np.testing.assert_array_equal(read.labels, [CLASS_TO_INDEX[o.classname] for o in evaluated])
        boxes = np.stack([o.box for o in evaluated])
        np.testing.assert_allclose(read.boxes[:, :6], boxes[:, :6], atol=1e-5)
        np.testing.assert_allclose(np.cos(read.boxes[:, 6] - boxes[:, 6]), 1.0, atol=1e-9)
        np.testing.assert_array_equal(read.boxes_2d, np.stack([o.box2d for o in evaluated]))
        # The reader's pixels are where the points were generated: their jpg colour is their RGB.
        np.testing.assert_allclose(read.image[read.pixels[:, 1], read.pixels[:, 0]] / 255, read.points[:, 3:],
                                   atol=1e-6)
    assert distractors > 0, "the reader's skipping of non-evaluated names was not exercised"
    assert summary["objects"] == sum(summary["class_counts"].values())


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_dataset_files_are_byte_identical_per_seed_whatever_the_workers(tmp_path, dataset):
    out, _ = dataset
    again = tmp_path / "again"
    generate_dataset(again, 4, 2, seed=5, height=H, width=W, num_workers=2)
    assert _tree_bytes(again) == _tree_bytes(out)
    other = tmp_path / "other"
    generate_dataset(other, 4, 2, seed=6, height=H, width=W)
    assert _tree_bytes(other)["label/000001.txt"] != _tree_bytes(out)["label/000001.txt"]


def test_mat_files_are_deterministic_and_loadable():
    points = np.random.default_rng(0).random((50, 6), dtype=np.float32)
    for compress in (False, True):
        data = mat_bytes(points, compress)
        assert data == mat_bytes(points, compress)
        np.testing.assert_array_equal(scipy.io.loadmat(io.BytesIO(data))["instance"], points)


def test_interrupted_run_leaves_nothing_and_existing_data_is_protected(tmp_path, monkeypatch):
    out = tmp_path / "data"
    real = writer_module.generate_scene

    def failing(rng, height, width):
        failing.calls += 1
        if failing.calls == 3:
            raise KeyboardInterrupt
        return real(rng, height, width)

    failing.calls = 0
    monkeypatch.setattr(writer_module, "generate_scene", failing)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(out, 3, 1, seed=0, height=H, width=W)
    assert list(tmp_path.iterdir()) == []

    monkeypatch.setattr(writer_module, "generate_scene", real)
    out.mkdir()
    (out / "keep.txt").write_text("old")
    with pytest.raises(FileExistsError, match="overwrite"):
        generate_dataset(out, 1, 1, seed=0, height=H, width=W)
    assert (out / "keep.txt").read_text() == "old"

    failing.calls = 0
    monkeypatch.setattr(writer_module, "generate_scene", failing)
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(out, 3, 1, seed=0, height=H, width=W, overwrite=True)
    assert (out / "keep.txt").read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["data"]

    monkeypatch.setattr(writer_module, "generate_scene", real)
    generate_dataset(out, 1, 1, seed=0, height=H, width=W, overwrite=True)
    assert not (out / "keep.txt").exists() and (out / "depth" / "000002.mat").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]

    empty = tmp_path / "empty"
    empty.mkdir()
    generate_dataset(empty, 1, 1, seed=0, height=H, width=W)
    assert (empty / "label" / "000001.txt").is_file()


def test_the_validation_split_does_not_depend_on_the_training_splits_size(dataset, tmp_path):
    """Validation scenes come from their own stream: growing the training split keeps them (a
    learning-curve sweep compares like with like), and no dataset of the same seed trains on them."""
    out, _ = dataset
    larger = tmp_path / "larger"
    generate_dataset(larger, 7, 1, seed=5, height=H, width=W)
    assert (larger / "image" / "000008.jpg").read_bytes() == (out / "image" / "000005.jpg").read_bytes()
    assert (larger / "depth" / "000008.mat").read_bytes() == (out / "depth" / "000005.mat").read_bytes()
    training = {(larger / "image" / f"{i:06d}.jpg").read_bytes() for i in range(1, 8)}
    assert not training & {(out / "image" / f"{i:06d}.jpg").read_bytes() for i in (5, 6)}
    with pytest.raises(ValueError, match="split must be one of"):
        scene_rng(5, 1, "test")


@pytest.mark.parametrize("kwargs, field", [
    ({"num_train": -1}, "num_train"), ({"num_val": 1.5}, "num_val"), ({"seed": -2}, "seed"),
    ({"num_workers": 0}, "num_workers"), ({"height": 8}, "height"),
    ({"num_train": 0}, "num_train must be an integer >= 1"), ({"num_val": 0}, "num_val must be an integer >= 1"),
])
def test_generate_dataset_rejects_bad_arguments(tmp_path, kwargs, field):
    arguments = {"num_train": 1, "num_val": 1, "seed": 0, "height": H, "width": W} | kwargs
    with pytest.raises(ValueError, match=field):
        generate_dataset(tmp_path / "out", **arguments)
    assert not (tmp_path / "out").exists()


def test_a_dataset_written_meanwhile_by_another_process_is_not_replaced(tmp_path, monkeypatch):
    """Two first runs at once: the one that finishes second used to replace the other's dataset."""
    out = tmp_path / "data"
    real = writer_module.generate_scene

    def other_process_finishes_first(rng, height, width):
        if not other_process_finishes_first.done:
            other_process_finishes_first.done = True
            generate_dataset(out, 1, 1, seed=7, height=H, width=W)
        return real(rng, height, width)

    other_process_finishes_first.done = False

    monkeypatch.setattr(writer_module, "generate_scene", other_process_finishes_first)
    with pytest.raises(FileExistsError, match="another process wrote a dataset there"):
        generate_dataset(out, 2, 1, seed=0, height=H, width=W)
    assert (out / "train_data_idx.txt").read_text() == "1\n"     # the other's, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def test_what_a_killed_run_left_is_removed_and_a_live_run_is_left_alone(tmp_path):
    import os
    import socket

    host = socket.gethostname()
    dead = tmp_path / f".data.tmp-{host}-{2**22 + 12345}-abcd"     # above pid_max's default
    alive = tmp_path / f".data.tmp-{host}-{os.getpid()}-efgh"
    elsewhere = tmp_path / f".data.tmp-another-host-{2**22 + 12345}-ijkl"
    for folder in (dead, alive, elsewhere):
        (folder / "image").mkdir(parents=True)
    generate_dataset(tmp_path / "data", 1, 1, seed=0, height=H, width=W)
    assert not dead.exists() and alive.exists() and elsewhere.exists()


def test_a_link_is_written_through(tmp_path):
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target)
    generate_dataset(link, 1, 1, seed=0, height=H, width=W)
    assert link.is_symlink() and (target / "train_data_idx.txt").is_file()
    generate_dataset(link, 2, 1, seed=0, height=H, width=W, overwrite=True)
    assert link.is_symlink() and (target / "train_data_idx.txt").read_text() == "1\n2\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link", "target"]


def test_ensure_dataset_reuses_replaces_or_refuses(tmp_path):
    from mtc.data.errors import DataError
    from mtc.data.synth.writer import GENERATOR_VERSION, META_FILE, ensure_dataset

    out = tmp_path / "data"
    assert ensure_dataset(out, 2, 1, seed=0, height=H, width=W) == "written"
    label = out / "label" / "000001.txt"
    written = label.stat().st_mtime_ns
    assert ensure_dataset(out, 2, 1, seed=0, height=H, width=W) == "reused"
    assert label.stat().st_mtime_ns == written
    # An older generator's data (its record has no version) are made afresh.
    meta = json.loads((out / META_FILE).read_text())
    assert meta["version"] == GENERATOR_VERSION
    del meta["version"]
    (out / META_FILE).write_text(json.dumps(meta))
    label.write_text("stale\n")
    assert ensure_dataset(out, 2, 1, seed=0, height=H, width=W) == "replaced"
    assert label.read_text() != "stale\n" and json.loads((out / META_FILE).read_text())["version"] == GENERATOR_VERSION
    with pytest.raises(DataError, match=r"data: this folder holds synthetic data of other settings: seed 0 "
                                        r"\(asked: 3\), num_train 2 \(asked: 5\)"):
        ensure_dataset(out, 5, 1, seed=3, height=H, width=W)
    (out / META_FILE).unlink()          # a dataset of the user's own: taken as it is
    assert ensure_dataset(out, 5, 1, seed=3, height=H, width=W) == "reused"
    # A folder of other things (data.root mistyped onto the user's own): a line that names it, no
    # traceback advising --overwrite, a flag mtc-train does not have, onto the user's files.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    with pytest.raises(DataError, match=r"mine: this folder is not empty and holds no dataset"):
        ensure_dataset(tmp_path / "mine", 2, 1, seed=0, height=H, width=W)
    assert sorted(path.name for path in (tmp_path / "mine").iterdir()) == ["notes.txt"]
    with pytest.raises(DataError, match=r"notes.txt: is a file, not a folder"):
        ensure_dataset(tmp_path / "mine" / "notes.txt", 2, 1, seed=0, height=H, width=W)


def test_mtc_data_synth_reuse_and_its_errors(tmp_path, capsys):
    from mtc.cli.data import main

    out = tmp_path / "data"
    size = ["--height", str(H), "--width", str(W)]
    assert main(["synth", str(out), "--train", "1", "--val", "1", "--reuse", *size]) == 0
    assert main(["synth", str(out), "--train", "1", "--val", "1", "--reuse", *size]) == 0
    printed = capsys.readouterr().out
    assert f"{out}: written" in printed and f"{out}: reused" in printed
    assert main(["synth", str(out), "--train", "2", "--val", "1", "--reuse", *size]) == 2
    assert "num_train 1 (asked: 2)" in capsys.readouterr().err
    assert main(["synth", str(out), "--train", "1", "--val", "1", "--reuse", "--overwrite", *size]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["synth", str(tmp_path / "other"), "--train", "2", "--val", "0", *size]) == 2
    assert "mtc-data synth: error: --val must be at least 1 (scenes in the split), got 0" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()
    with pytest.raises(SystemExit) as exit_code:  # accepted, for mtc-data check too, before
        main(["synth", str(tmp_path / "other"), "--train", "1", "--val", "1", "--workers", "-3", *size])
    assert exit_code.value.code == 2 and "argument --workers: must be a whole number >= 1, got -3" in capsys.readouterr().err
    # An OSError (here: a file where a parent folder should be) is one line, not a traceback.
    (tmp_path / "afile").write_text("x")
    assert main(["synth", str(tmp_path / "afile" / "data"), "--train", "1", "--val", "1", *size]) == 2
    assert capsys.readouterr().err == f"mtc-data synth: error: OUT {tmp_path}/afile/data: {tmp_path}/afile is not a folder\n"


def test_mtc_data_names_an_output_folder_it_cannot_write(tmp_path, sunrgbd_mini, capsys, monkeypatch):
    """Every mtc-data command that writes refuses a file in the way before any work, naming the
    option: "[Errno 20] Not a directory: '.../points/000001.source.json'" (cache) and "[Errno 17]
    File exists: '...'" (preview) named neither."""
    from mtc.cli.data import main

    afile = tmp_path / "afile"
    afile.write_text("x")
    for argv, what in [(["cache", str(sunrgbd_mini), "--cache-dir", str(afile)], f"--cache-dir {afile}"),
                       (["preview", str(sunrgbd_mini), "1", "--out", str(afile / "scene.png")], f"--out's folder {afile}"),
                       (["convert", str(tmp_path), str(afile / "out")], f"OUT {afile}/out")]:
        assert main(argv) == 2, argv
        assert capsys.readouterr().err == f"mtc-data {argv[0]}: error: {what}: {afile} is not a folder\n"
    assert afile.read_text() == "x"
    # A folder that is there is not judged: a complete dataset in a read-only place is reused, not written.
    import mtc.cli.data

    data = tmp_path / "data"
    size = ["--height", str(H), "--width", str(W)]
    assert main(["synth", str(data), "--train", "1", "--val", "1", "--reuse", *size]) == 0
    monkeypatch.setattr(mtc.cli.data, "unwritable_folder_problem", lambda folder: f"{folder} is not writable")
    assert main(["synth", str(data), "--train", "1", "--val", "1", "--reuse", *size]) == 0
    assert f"{data}: reused" in capsys.readouterr().out
    assert main(["synth", str(tmp_path / "new"), "--train", "1", "--val", "1", *size]) == 2
    assert "is not writable" in capsys.readouterr().err
    # A command that writes whatever is there is judged even in a folder that exists.
    assert main(["preview", str(sunrgbd_mini), "1", "--out", str(tmp_path / "scene.png")]) == 2
    assert capsys.readouterr().err == f"mtc-data preview: error: --out's folder {tmp_path}: {tmp_path} is not writable\n"


def test_generate_dataset_refuses_a_file_as_output(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    with pytest.raises(FileExistsError, match="not a folder"):
        generate_dataset(target, 1, 1, seed=0, height=H, width=W, overwrite=True)


def test_rays_parallel_to_room_faces_hit_the_room():
    """scene_rng(0, 220) (scene 220 of generator version 2's seed 0) has pixel rays with an exactly
    zero direction component; they used to get depth -inf from the parallel faces (inf * 0 = NaN
    downstream)."""
    import warnings

    from mtc.data.synth import generate_scene, scene_rng

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        scene = generate_scene(scene_rng(0, 220), 240, 320)
    assert np.isfinite(scene.points).all()
    assert np.isfinite(scene.depth).all() and (scene.depth >= 0).all()


@pytest.mark.parametrize("synthesize, message", [
    ({"val": 0}, r"data\.synthesize\.val must be a whole number of scenes >= 1, got 0"),
    ({"train": 2.5}, r"data\.synthesize\.train must be a whole number"),
    ({"scenes": 10}, r"data\.synthesize has unknown keys \['scenes'\]"),
])
def test_the_synthetic_datamodule_names_a_bad_synthesize_key(tmp_path, synthesize, message):
    from mtc.data.synthetic_datamodule import SyntheticDataModule

    with pytest.raises(ValueError, match=message):
        SyntheticDataModule(tmp_path / "data", synthesize=synthesize)
    assert not (tmp_path / "data").exists()


def test_re_synthesising_an_older_generators_data_is_said_loudly(tmp_path, caplog):
    """mtc-eval of a checkpoint from before re-synthesises the data in place: its table will differ."""
    from mtc.data.synth.writer import GENERATOR_VERSION, META_FILE
    from mtc.data.synthetic_datamodule import SyntheticDataModule

    root = tmp_path / "data"
    module = SyntheticDataModule(root, synthesize={"train": 1, "val": 1, "height": H, "width": W})
    module.prepare_data()
    meta = json.loads((root / META_FILE).read_text())
    (root / META_FILE).write_text(json.dumps({**meta, "version": GENERATOR_VERSION - 1}))
    with caplog.at_level("WARNING", logger="mtc.data.synthetic_datamodule"):
        module.prepare_data()
    assert f"its scenes came from an older generator (now version {GENERATOR_VERSION})" in caplog.text
    assert "an earlier run's table is not reproduced on them" in caplog.text
    assert json.loads((root / META_FILE).read_text())["version"] == GENERATOR_VERSION

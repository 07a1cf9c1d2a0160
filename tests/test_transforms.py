"""Augmentation pieces: exact point <-> pixel bookkeeping, boxes that follow the points, mmseg's
photometric distortion, normalisation, and the configuration's validation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mtc.geometry import box_corners, depth_to_pixel, pixel_to_depth, points_in_boxes, rotation_z
from mtc.data.transforms import (
    IMAGENET_MEAN_RGB,
    IMAGENET_STD_RGB,
    AugmentationConfig,
    ImageResize,
    PhotometricConfig,
    PhotometricParams,
    PointTransform,
    apply_photometric,
    draw_photometric,
    floor_height,
    normalize_depth,
    normalize_image,
    random_point_transform,
    random_short_side,
    resized_shape,
    sample_point_indices,
)

FAST = settings(max_examples=40, deadline=None)


def bilinear_reference(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Plain bilinear sampling of an (H, W, C) image at 0-based (u, v), edges clamped."""
    height, width = image.shape[:2]
    x = np.clip(uv[:, 0], 0, width - 1)
    y = np.clip(uv[:, 1], 0, height - 1)
    x0 = np.minimum(np.floor(x).astype(int), max(width - 2, 0))
    y0 = np.minimum(np.floor(y).astype(int), max(height - 2, 0))
    x1, y1 = np.minimum(x0 + 1, width - 1), np.minimum(y0 + 1, height - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = image.astype(np.float64)
    return (im[y0, x0] * (1 - fx) * (1 - fy) + im[y0, x1] * fx * (1 - fy)
            + im[y1, x0] * (1 - fx) * fy + im[y1, x1] * fx * fy)


# -- a synthetic camera whose points know their pixels exactly ----------------------------------
@st.composite
def camera_scenes(draw):
    """A random tilted camera, image size and points back-projected from known pixels."""
    height = draw(st.integers(20, 120))
    width = draw(st.integers(20, 160))
    focal = draw(st.floats(0.6, 1.6)) * max(height, width)
    K = np.array([[focal, 0, width / 2 + draw(st.floats(-3, 3))],
                  [0, focal * draw(st.floats(0.9, 1.1)), height / 2 + draw(st.floats(-3, 3))], [0, 0, 1]])
    tilt, roll = draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.1, 0.1))
    rx = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    ry = np.array([[math.cos(roll), 0, math.sin(roll)], [0, 1, 0], [-math.sin(roll), 0, math.cos(roll)]])
    Rtilt = rx @ ry
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    pixels = np.stack([rng.integers(0, width, 200), rng.integers(0, height, 200)], 1).astype(np.float64)
    depth = rng.uniform(0.5, 8.0, 200)
    points = pixel_to_depth(pixels, depth, Rtilt, K)
    return points, pixels, Rtilt, K, (height, width)


point_transforms = st.builds(PointTransform, flip_x=st.booleans(), rotation=st.floats(-math.pi / 6, math.pi / 6),
                             scale=st.floats(0.85, 1.15))


@FAST
@given(camera_scenes(), point_transforms, st.integers(8, 300))
def test_augmented_points_project_onto_their_pixels_in_the_augmented_image(scene, transform, short_side):
    """Property (a) and (c): depth_to_pixel(points_aug, Rtilt_aug, K_aug) is the point's pixel in
    the resized image, and that pixel lies inside the image."""
    points, pixels, Rtilt, K, image_hw = scene
    resize = ImageResize.to_short_side(image_hw, short_side)
    points_aug = transform.apply_points(points)
    uv, depth = depth_to_pixel(points_aug, transform.apply_rtilt(Rtilt), resize.apply_intrinsics(K))
    expected = resize.map_pixels(pixels)
    np.testing.assert_allclose(uv, expected, atol=1e-6)
    assert (depth > 0).all()
    target_h, target_w = resize.target_hw
    assert (expected[:, 0] > -0.5).all() and (expected[:, 0] < target_w - 0.5).all()
    assert (expected[:, 1] > -0.5).all() and (expected[:, 1] < target_h - 0.5).all()


@FAST
@given(st.integers(4, 120), st.integers(4, 160), st.integers(4, 300), st.integers(0, 2**31))
def test_resized_linear_ramp_sampled_at_the_mapped_pixel_gives_the_original_pixel(height, width, short_side, seed):
    """Property (b): cv2's bilinear resize of a ramp image (value = own (u, v)), sampled bilinearly
    at map_pixels(u, v), gives (u, v) back wherever no border clamping is involved."""
    resize = ImageResize.to_short_side((height, width), short_side)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    ramp = resize.apply_image(np.stack([u, v], -1))
    assert ramp.shape[:2] == resize.target_hw
    rng = np.random.default_rng(seed)
    pixels = np.stack([rng.integers(0, width, 300), rng.integers(0, height, 300)], 1).astype(np.float64)
    mapped = resize.map_pixels(pixels)
    # The four resized pixels around the sample must come from inside the source image.
    scale = resize.scale_uv
    low = (np.floor(mapped) + 0.5) / scale - 0.5
    high = (np.floor(mapped) + 1.5) / scale - 0.5
    interior = ((low >= 0) & (high <= np.array([width, height]) - 1)).all(1)
    interior &= (np.floor(mapped) + 1 <= np.array(resize.target_hw[::-1]) - 1).all(1)
    sampled = bilinear_reference(ramp, mapped)
    np.testing.assert_allclose(sampled[interior], pixels[interior], atol=2e-3)
    # At the border cv2 clamps the source coordinate of the outermost resized pixel, which lies
    # 0.5 / scale - 0.5 source pixels from the edge (inside when shrinking, outside when
    # enlarging), into the image: no sample is off by more.
    clamp = np.abs(0.5 / scale - 0.5)
    assert (np.abs(sampled - pixels) <= clamp + 2e-3).all()


def test_resize_maps_the_image_edges_onto_the_image_edges():
    resize = ImageResize((530, 730), (480, 661))
    np.testing.assert_allclose(resize.map_pixels(np.array([[-0.5, -0.5], [729.5, 529.5]])),
                               [[-0.5, -0.5], [660.5, 479.5]])
    assert resized_shape(530, 730, 480) == (480, 661)
    assert resized_shape(730, 530, 480) == (661, 480)
    assert resized_shape(530, 730, 530) == (530, 730)
    assert ImageResize.to_short_side((530, 730), None).is_identity
    np.testing.assert_array_equal(ImageResize((5, 7), (5, 7)).apply_intrinsics(np.eye(3) * 2), np.eye(3) * 2)


def _source_under_centres(source: int, target: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact source index under each destination pixel centre, floor((d + 0.5) source / target),
    and whether the centre falls exactly on a source pixel boundary (either side is right)."""
    numerator = (2 * np.arange(target) + 1) * source
    return numerator // (2 * target), numerator % (2 * target) == 0


@FAST
@given(st.integers(1, 80), st.integers(1, 80), st.integers(1, 200))
def test_nearest_resize_takes_the_source_pixel_under_each_destination_centre(height, width, short_side):
    # Each pixel's value names it, so the output says which source pixel it copied.
    code = np.arange(height * width, dtype=np.uint16).reshape(height, width)
    resize = ImageResize.to_short_side((height, width), short_side)
    out = resize.apply_nearest(code).astype(np.int64)
    assert out.shape == resize.target_hw
    # Rows of the output against source rows, columns (transposed to rows) against source columns.
    for copied, source, target in ((out // width, height, resize.target_hw[0]),
                                   ((out % width).T, width, resize.target_hw[1])):
        index, tie = _source_under_centres(source, target)
        ok = (copied == index[:, None]) | (tie[:, None] & (copied == index[:, None] - 1))
        assert ok.all()


def test_resize_rejects_an_image_of_another_size():
    with pytest.raises(ValueError, match="expects"):
        ImageResize((10, 20), (20, 40)).apply_image(np.zeros((11, 20, 3), np.uint8))
    with pytest.raises(ValueError, match="positive"):
        resized_shape(0, 10, 5)


# -- point transforms ---------------------------------------------------------------------------
def test_point_transform_matrices_are_the_documented_ones():
    np.testing.assert_allclose(PointTransform(flip_x=True).matrix, np.diag([-1.0, 1, 1]))
    np.testing.assert_allclose(PointTransform(rotation=math.pi / 2).apply_points(np.array([[1.0, 0, 0]])),
                               [[0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(PointTransform(scale=2.0).matrix, 2 * np.eye(3))
    # Mirror first, then rotate, then scale.
    t = PointTransform(flip_x=True, rotation=0.3, scale=1.1)
    expected = 1.1 * rotation_z(np.array([0.3]))[0] @ np.diag([-1.0, 1, 1])
    np.testing.assert_allclose(t.matrix, expected)
    np.testing.assert_array_equal(PointTransform().matrix, np.eye(3))


@st.composite
def boxes_and_points(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    count = draw(st.integers(1, 4))
    boxes = np.concatenate([rng.uniform(-3, 3, (count, 3)), rng.uniform(0.3, 2.0, (count, 3)),
                            rng.uniform(-math.pi, math.pi, (count, 1))], 1)
    points = rng.uniform(-4, 4, (400, 3))
    return boxes, points


@FAST
@given(boxes_and_points(), point_transforms)
def test_boxes_follow_the_points(data, transform):
    boxes, points = data
    boxes_aug = transform.apply_boxes(boxes)
    points_aug = transform.apply_points(points)
    # Corners: the transformed box has the transformed corners (as a set: a mirror reorders them).
    corners = box_corners(boxes) @ transform.matrix.T
    corners_aug = box_corners(boxes_aug)
    for before, after in zip(corners, corners_aug):
        distances = np.linalg.norm(before[:, None] - after[None], axis=-1)
        assert distances.min(1).max() < 1e-9
    # Membership: identical, away from the faces (5 mm margin either side).
    inside = points_in_boxes(points, boxes)
    clear = points_in_boxes(points, boxes, eps=0.005) == points_in_boxes(points, boxes, eps=-0.005)
    inside_aug = points_in_boxes(points_aug, boxes_aug)
    np.testing.assert_array_equal(inside_aug[clear.all(1)], inside[clear.all(1)])


def test_random_point_transform_ranges_and_switches():
    rng = np.random.default_rng(0)
    config = AugmentationConfig()
    transforms = [random_point_transform(rng, config) for _ in range(2000)]
    flips = np.mean([t.flip_x for t in transforms])
    angles = np.array([t.rotation for t in transforms])
    scales = np.array([t.scale for t in transforms])
    assert 0.45 < flips < 0.55
    assert np.abs(angles).max() <= math.radians(30) and np.abs(angles).max() > math.radians(29)
    assert scales.min() >= 0.85 and scales.max() <= 1.15 and scales.max() - scales.min() > 0.29
    assert random_point_transform(rng, AugmentationConfig.none()) == PointTransform()
    # Switching one step off leaves the other steps' draws as they were.
    both = random_point_transform(np.random.default_rng(5), config)
    no_flip = random_point_transform(np.random.default_rng(5), AugmentationConfig(flip_x=False))
    assert (no_flip.rotation, no_flip.scale) == (both.rotation, both.scale) and not no_flip.flip_x


# -- sampling and height ------------------------------------------------------------------------
def test_sampling_without_replacement_when_the_cloud_is_large_enough():
    indices = sample_point_indices(1000, 600, np.random.default_rng(1))
    assert indices.dtype == np.int64 and len(indices) == 600 and len(np.unique(indices)) == 600
    assert indices.min() >= 0 and indices.max() < 1000
    np.testing.assert_array_equal(indices, sample_point_indices(1000, 600, np.random.default_rng(1)))
    assert not np.array_equal(indices, sample_point_indices(1000, 600, np.random.default_rng(2)))


def test_sampling_a_small_cloud_keeps_every_point_and_repeats_some():
    indices = sample_point_indices(300, 1000, np.random.default_rng(0))
    assert len(indices) == 1000
    assert set(indices.tolist()) == set(range(300))
    with pytest.raises(ValueError, match="empty"):
        sample_point_indices(0, 10, np.random.default_rng(0))
    with pytest.raises(ValueError, match="num_points"):
        sample_point_indices(10, 0, np.random.default_rng(0))


def test_floor_height_is_the_first_percentile():
    z = np.random.default_rng(0).uniform(-1.5, 2.0, 10001)
    assert floor_height(z) == pytest.approx(np.sort(z)[100])


# -- photometric distortion ---------------------------------------------------------------------
def mmseg_reference(image: np.ndarray, params: PhotometricParams) -> np.ndarray:
    """mmseg's PhotoMetricDistortion written out as mmseg does it (whole-image float arithmetic)."""
    def convert(img, alpha=1.0, beta=0.0):
        return np.clip(img.astype(np.float32) * np.float32(alpha) + np.float32(beta), 0, 255).astype(np.uint8)

    img = image.copy()
    if params.brightness is not None:
        img = convert(img, beta=params.brightness)
    if params.contrast is not None and params.contrast_first:
        img = convert(img, alpha=params.contrast)
    if params.saturation is not None:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        hsv[:, :, 1] = convert(hsv[:, :, 1], alpha=params.saturation)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if params.hue is not None:
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        hsv[:, :, 0] = (hsv[:, :, 0].astype(int) + params.hue) % 180
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if params.contrast is not None and not params.contrast_first:
        img = convert(img, alpha=params.contrast)
    return img


maybe = lambda strategy: st.none() | strategy  # noqa: E731


@FAST
@given(maybe(st.floats(-32, 32)), maybe(st.floats(0.5, 1.5)), st.booleans(), maybe(st.floats(0.5, 1.5)),
       maybe(st.integers(-18, 17)), st.integers(0, 2**31))
def test_photometric_distortion_matches_mmseg(brightness, contrast, contrast_first, saturation, hue, seed):
    image = np.random.default_rng(seed).integers(0, 256, (17, 23, 3)).astype(np.uint8)
    params = PhotometricParams(brightness, contrast, contrast_first, saturation, hue)
    out = apply_photometric(image, params)
    expected = mmseg_reference(image, params)
    assert out.dtype == np.uint8 and out.shape == image.shape
    if saturation is not None and hue is not None:
        # One HSV round trip instead of mmseg's two: uint8 HSV rounding may differ a little.
        assert np.abs(out.astype(int) - expected).mean() < 3
    else:
        np.testing.assert_array_equal(out, expected)


def test_hue_shift_of_pure_colours():
    red = np.full((1, 1, 3), (255, 0, 0), np.uint8)
    np.testing.assert_array_equal(apply_photometric(red, PhotometricParams(hue=60)), [[[0, 255, 0]]])
    np.testing.assert_array_equal(apply_photometric(red, PhotometricParams(hue=-60)), [[[0, 0, 255]]])
    np.testing.assert_array_equal(apply_photometric(red, PhotometricParams()), red)


def test_photometric_draws_follow_mmseg_probabilities_and_ranges():
    rng = np.random.default_rng(0)
    draws = [draw_photometric(rng, PhotometricConfig()) for _ in range(4000)]
    for name in ("brightness", "contrast", "saturation", "hue"):
        on = np.mean([getattr(d, name) is not None for d in draws])
        assert 0.46 < on < 0.54, name
    brightness = [d.brightness for d in draws if d.brightness is not None]
    hues = {d.hue for d in draws if d.hue is not None}
    assert max(map(abs, brightness)) <= 32 and hues == set(range(-18, 18))
    assert 0.46 < np.mean([d.contrast_first for d in draws]) < 0.54
    with pytest.raises(ValueError, match="uint8"):
        apply_photometric(np.zeros((2, 2, 3), np.float32), PhotometricParams())


# -- normalisation ------------------------------------------------------------------------------
def test_normalisation_of_rgb_and_depth():
    mean = np.array(IMAGENET_MEAN_RGB)
    std = np.array(IMAGENET_STD_RGB)
    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, 0] = (0, 0, 0)
    rgb[0, 1] = (255, 255, 255)
    rgb[1, 2] = (124, 116, 104)
    depth = np.array([[0.0, 4.0, 8.0], [10.0, 2.0, 1.0]], np.float32)
    out = normalize_image(rgb, depth, max_depth=8.0)
    assert out.shape == (4, 2, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[:3, 0, 0], -mean / std, rtol=1e-6)
    np.testing.assert_allclose(out[:3, 0, 1], (255 - mean) / std, rtol=1e-6)
    np.testing.assert_allclose(out[:3, 1, 2], (np.array([124, 116, 104]) - mean) / std, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out[3], [[0, 0.5, 1], [1, 0.25, 0.125]])
    np.testing.assert_allclose(normalize_depth(depth, 4.0), [[0, 1, 1], [1, 0.5, 0.25]])
    with pytest.raises(ValueError, match="max_depth"):
        normalize_depth(depth, 0.0)
    with pytest.raises(ValueError, match="H, W"):
        normalize_image(rgb, depth[:1])


# -- configuration ------------------------------------------------------------------------------
def test_config_from_a_mapping_and_its_errors():
    config = AugmentationConfig.from_value({"scale_range": [0.9, 1.1], "photometric_config": {"hue_delta": 10}})
    assert config.scale_range == (0.9, 1.1) and config.photometric_config.hue_delta == 10
    assert AugmentationConfig.from_value(None) == AugmentationConfig()
    with pytest.raises(ValueError, match="unknown AugmentationConfig field"):
        AugmentationConfig.from_value({"flip": True})
    with pytest.raises(ValueError, match="scale_range"):
        AugmentationConfig(scale_range=(1.2, 0.8))
    with pytest.raises(ValueError, match="flip_probability"):
        AugmentationConfig(flip_probability=1.5)
    with pytest.raises(ValueError, match="short_side_range"):
        AugmentationConfig(short_side_range=(480.5, 600))
    with pytest.raises(ValueError, match="contrast_range"):
        PhotometricConfig(contrast_range=(float("nan"), 1.0))
    with pytest.raises(ValueError, match="augmentation must be"):
        AugmentationConfig.from_value(3)
    # What Hydra hands over: a DictConfig with ListConfigs inside.
    from omegaconf import OmegaConf

    hydra = AugmentationConfig.from_value(OmegaConf.create({"short_side_range": [500, 550], "flip_x": False}))
    assert hydra.short_side_range == (500, 550) and not hydra.flip_x


def test_random_short_side_covers_the_inclusive_range():
    rng = np.random.default_rng(0)
    sides = {random_short_side(rng, (480, 483)) for _ in range(200)}
    assert sides == {480, 481, 482, 483}

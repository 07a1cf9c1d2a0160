"""Point and image augmentation of SUN RGB-D scenes, as small composable pieces.

Every piece keeps each point's pixel exact (paper supplement; VoteNet / ImVoteNet augmentation):

* **Points** move by one 3x3 matrix ``A`` (``p_aug = A p``): a mirror of x (``x -> -x``), then a
  rotation about +z, then a uniform scale, so ``A = s R_z(angle) F``. Boxes follow through
  :func:`mtc.geometry.flip_boxes_x`, :func:`~mtc.geometry.rotate_boxes_z` and
  :func:`~mtc.geometry.scale_boxes` (same order). ``A`` is folded into the calibration,
  ``Rtilt_aug = A @ Rtilt``, so ``depth_to_pixel(p_aug, Rtilt_aug, K) == depth_to_pixel(p, Rtilt, K)``.
  The image is **not** mirrored (as ImVoteNet): the mirrored points still project onto their
  original pixels, through the mirrored Rtilt.
* **The image** moves only by a resize from ``(H, W)`` to ``(H', W')``. With cv2's pixel-centre
  convention a 0-based pixel maps as ``u' = (u + 0.5) W'/W - 0.5`` (same for v with ``H'/H``);
  the RGB image is resized bilinearly, the segmentation mask and the depth image with exact
  nearest neighbour (``cv2.INTER_NEAREST_EXACT``: destination pixel ``d`` takes source pixel
  ``floor((d + 0.5) W/W')``, i.e. the source pixel under its centre), so labels and depths are
  never blended. The resize is folded into the intrinsics, ``K_aug = S @ K``, with ``S`` applying
  the same map to the 1-based pixels that K produces (see :mod:`mtc.geometry.calibration`).
* Photometric distortion and normalisation change values only, never positions.

All randomness comes from an explicit ``numpy.random.Generator``, so a sample is a pure function
of its seed (see :mod:`mtc.data.dataset` for how the seeds are derived).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields

import cv2
import numpy as np
import torch

from ..checks import whole_number
from ..geometry import flip_boxes_x, rotate_boxes_z, rotation_z, scale_boxes
from ..geometry.calibration import MATLAB_PIXEL_OFFSET

# ImageNet statistics of RGB in [0, 255] (torchvision's, times 255).
IMAGENET_MEAN_RGB = (123.675, 116.28, 103.53)
IMAGENET_STD_RGB = (58.395, 57.12, 57.375)
# The SUN RGB-D toolbox clips depth at 8 m when it builds the point clouds (the four real scenes
# reach 8.00005 m), so depth / 8 fills [0, 1] and almost nothing is clipped.
DEFAULT_MAX_DEPTH = 8.0
# Floor height estimate: this percentile of the points' z. VoteNet takes np.percentile(z, 0.99), the
# 0.99th percentile; the two differ by a point or so of the lowest 1 %, a negligible height.
FLOOR_PERCENTILE = 1.0


# -- configuration ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PhotometricConfig:
    """mmseg's ``PhotoMetricDistortion`` parameters (its defaults)."""

    brightness_delta: float = 32.0
    contrast_range: tuple[float, float] = (0.5, 1.5)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    hue_delta: int = 18

    def __post_init__(self) -> None:
        object.__setattr__(self, "contrast_range", _range("contrast_range", self.contrast_range, 0.0))
        object.__setattr__(self, "saturation_range", _range("saturation_range", self.saturation_range, 0.0))
        if not 0 <= self.brightness_delta <= 255:
            raise ValueError(f"brightness_delta must be in [0, 255], got {self.brightness_delta}")
        if not 0 <= int(self.hue_delta) <= 180:
            raise ValueError(f"hue_delta must be in [0, 180], got {self.hue_delta}")


@dataclass(frozen=True)
class AugmentationConfig:
    """Training augmentation (paper supplement); every step has its own switch.

    Points: mirror x with ``flip_probability``, rotate about z by U(-max_rotation_deg,
    +max_rotation_deg), scale by U(scale_range). Image: resize so that the shorter side is a
    uniformly drawn integer of ``short_side_range`` (inclusive), then mmseg's photometric distortion.
    """

    flip_x: bool = True
    flip_probability: float = 0.5
    rotate_z: bool = True
    max_rotation_deg: float = 30.0
    scale: bool = True
    scale_range: tuple[float, float] = (0.85, 1.15)
    resize: bool = True
    short_side_range: tuple[int, int] = (480, 600)
    photometric: bool = True
    photometric_config: PhotometricConfig = field(default_factory=PhotometricConfig)

    def __post_init__(self) -> None:
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ValueError(f"flip_probability must be in [0, 1], got {self.flip_probability}")
        if not 0.0 <= self.max_rotation_deg <= 180.0:
            raise ValueError(f"max_rotation_deg must be in [0, 180], got {self.max_rotation_deg}")
        object.__setattr__(self, "scale_range", _range("scale_range", self.scale_range, 1e-6))
        low, high = _range("short_side_range", self.short_side_range, 1)
        if low != int(low) or high != int(high):
            raise ValueError(f"short_side_range must be integers, got {self.short_side_range}")
        object.__setattr__(self, "short_side_range", (int(low), int(high)))
        if isinstance(self.photometric_config, Mapping):
            object.__setattr__(self, "photometric_config", _from_mapping(PhotometricConfig, self.photometric_config))

    @classmethod
    def none(cls) -> "AugmentationConfig":
        """Every augmentation switched off."""
        return cls(flip_x=False, rotate_z=False, scale=False, resize=False, photometric=False)

    @classmethod
    def from_value(cls, value: "AugmentationConfig | Mapping | None") -> "AugmentationConfig":
        """An AugmentationConfig from itself, a mapping (e.g. Hydra's DictConfig) or None (the defaults)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            return _from_mapping(cls, value)
        raise ValueError(f"augmentation must be an AugmentationConfig, a mapping or None, got {type(value).__name__}")


def _range(name: str, value, minimum: float) -> tuple[float, float]:
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a pair (low, high), got {value!r}") from error
    if not (math.isfinite(low) and math.isfinite(high)) or low < minimum or high < low:
        raise ValueError(f"{name} must satisfy {minimum} <= low <= high, got {value!r}")
    return low, high


def _from_mapping(cls, mapping: Mapping):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(mapping) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {unknown}; known: {sorted(known)}")
    # Lists (YAML, Hydra's ListConfig) become the tuples the dataclasses expect.
    return cls(**{key: tuple(v) if isinstance(v, Sequence) and not isinstance(v, str) else v
                  for key, v in mapping.items()})


# -- point sampling and height ---------------------------------------------------------------
def sample_point_indices(num_available: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """(num_points,) int64 indices into a cloud of ``num_available`` points, in random order.

    Without replacement when the cloud is large enough. A smaller cloud keeps every point once
    and fills the rest with points drawn with replacement (VoteNet redraws all with replacement,
    which can lose points that were measured).
    """
    if num_available <= 0:
        raise ValueError(f"cannot sample from an empty point cloud (num_available={num_available})")
    whole_number(num_points, "num_points", 1)
    if num_available >= num_points:
        return rng.choice(num_available, num_points, replace=False).astype(np.int64)
    extra = rng.integers(0, num_available, num_points - num_available)
    return rng.permutation(np.concatenate([np.arange(num_available), extra])).astype(np.int64)


def floor_height(z: np.ndarray) -> float:
    """Floor height estimate: the FLOOR_PERCENTILE-th percentile of z (VoteNet's ground estimate)."""
    return float(np.percentile(z, FLOOR_PERCENTILE))


# -- point transforms ------------------------------------------------------------------------
@dataclass(frozen=True)
class PointTransform:
    """``p -> s R_z(rotation) F p`` with ``F`` the x mirror when ``flip_x``; the identity by default."""

    flip_x: bool = False
    rotation: float = 0.0  # radians, counter-clockwise about +z
    scale: float = 1.0

    @property
    def matrix(self) -> np.ndarray:
        """(3, 3) float64 ``A`` with ``p_aug = A @ p``."""
        mirror = np.diag([-1.0 if self.flip_x else 1.0, 1.0, 1.0])
        rotation = rotation_z(np.array([self.rotation], dtype=np.float64))[0]
        return self.scale * rotation @ mirror

    def apply_points(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) float64 transformed points."""
        return np.asarray(xyz, dtype=np.float64) @ self.matrix.T

    def apply_boxes(self, boxes: np.ndarray) -> np.ndarray:
        """(M, 7) boxes -> (M, 7) boxes that contain the transformed points exactly as before."""
        boxes = np.asarray(boxes, dtype=np.float64)
        if self.flip_x:
            boxes = flip_boxes_x(boxes)
        if self.rotation != 0.0:
            boxes = rotate_boxes_z(boxes, self.rotation)
        if self.scale != 1.0:
            boxes = scale_boxes(boxes, self.scale)
        return boxes

    def apply_rtilt(self, Rtilt: np.ndarray) -> np.ndarray:
        """``A @ Rtilt``: the transformed points project onto the same pixels as the original ones."""
        return self.matrix @ np.asarray(Rtilt, dtype=np.float64)


def random_point_transform(rng: np.random.Generator, config: AugmentationConfig) -> PointTransform:
    """Draw a PointTransform; the draws happen whether or not a step is on, so switching one
    step off leaves the others' random values unchanged."""
    flip_draw, angle_draw, scale_draw = rng.random(3)
    low, high = config.scale_range
    max_angle = math.radians(config.max_rotation_deg)
    return PointTransform(
        flip_x=bool(config.flip_x and flip_draw < config.flip_probability),
        rotation=float((2 * angle_draw - 1) * max_angle) if config.rotate_z else 0.0,
        scale=float(low + (high - low) * scale_draw) if config.scale else 1.0,
    )


# -- image resize ----------------------------------------------------------------------------
def resized_shape(height: int, width: int, short_side: int) -> tuple[int, int]:
    """(H', W') with the shorter side exactly ``short_side`` and the aspect ratio kept (rounded)."""
    if height <= 0 or width <= 0 or short_side <= 0:
        raise ValueError(f"image size and short side must be positive, got {height}x{width}, {short_side}")
    scale = short_side / min(height, width)
    if height <= width:
        return short_side, max(1, round(width * scale))
    return max(1, round(height * scale)), short_side


@dataclass(frozen=True)
class ImageResize:
    """Resize from ``source_hw`` to ``target_hw`` and the matching maps of pixels and intrinsics."""

    source_hw: tuple[int, int]
    target_hw: tuple[int, int]

    @classmethod
    def to_short_side(cls, source_hw: tuple[int, int], short_side: int | None) -> "ImageResize":
        """Resize so the shorter side is ``short_side``; None keeps the size."""
        if short_side is None:
            return cls(tuple(source_hw), tuple(source_hw))
        return cls(tuple(source_hw), resized_shape(source_hw[0], source_hw[1], short_side))

    @property
    def is_identity(self) -> bool:
        return tuple(self.source_hw) == tuple(self.target_hw)

    @property
    def scale_uv(self) -> np.ndarray:
        """(2,) float64 ``(W'/W, H'/H)``."""
        return np.array([self.target_hw[1] / self.source_hw[1], self.target_hw[0] / self.source_hw[0]])

    def map_pixels(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) 0-based (u, v) in the source image -> (N, 2) float64 in the resized image."""
        return (np.asarray(uv, dtype=np.float64) + 0.5) * self.scale_uv - 0.5

    def apply_intrinsics(self, K: np.ndarray) -> np.ndarray:
        """K of the resized image: ``depth_to_pixel`` with it gives ``map_pixels`` of the old pixels.

        K produces 1-based pixels ``q = u + o`` (o = MATLAB_PIXEL_OFFSET); the map
        ``u' = s (u + 0.5) - 0.5`` reads ``q' = s q + (o - 0.5)(1 - s)`` in them.
        """
        sx, sy = self.scale_uv
        shift = MATLAB_PIXEL_OFFSET - 0.5
        S = np.array([[sx, 0.0, shift * (1 - sx)], [0.0, sy, shift * (1 - sy)], [0.0, 0.0, 1.0]])
        return S @ np.asarray(K, dtype=np.float64)

    def _resize(self, image: np.ndarray, interpolation: int) -> np.ndarray:
        if image.shape[:2] != tuple(self.source_hw):
            raise ValueError(f"image is {image.shape[:2]} but this resize expects {tuple(self.source_hw)}")
        if self.is_identity:
            return image
        return cv2.resize(image, (self.target_hw[1], self.target_hw[0]), interpolation=interpolation)

    def apply_image(self, image: np.ndarray) -> np.ndarray:
        """(H, W, C) image -> (H', W', C), bilinear (cv2 pixel-centre convention)."""
        return self._resize(image, cv2.INTER_LINEAR)

    def apply_nearest(self, image: np.ndarray) -> np.ndarray:
        """(H, W) labels or depth -> (H', W') by exact nearest neighbour (values never blended)."""
        return self._resize(image, cv2.INTER_NEAREST_EXACT)


def random_short_side(rng: np.random.Generator, short_side_range: tuple[int, int]) -> int:
    """A uniformly drawn integer of the inclusive range."""
    low, high = short_side_range
    return int(rng.integers(low, high + 1))


# -- photometric distortion and normalisation ------------------------------------------------
_IDENTITY_LUT = np.arange(256, dtype=np.float32)


def _value_lut(alpha: float = 1.0, beta: float = 0.0, base: np.ndarray = _IDENTITY_LUT) -> np.ndarray:
    # mmseg's ``convert``: float32 value * alpha + beta, clipped to [0, 255], truncated to uint8.
    return np.clip(base.astype(np.float32) * np.float32(alpha) + np.float32(beta), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class PhotometricParams:
    """One draw of the photometric distortion; None means the step is skipped."""

    brightness: float | None = None  # added to every value
    contrast: float | None = None    # every value multiplied by it
    contrast_first: bool = True      # contrast before (mmseg mode 1) or after saturation/hue
    saturation: float | None = None  # HSV saturation multiplied by it
    hue: int | None = None           # added to OpenCV's 0..179 hue, modulo 180


def draw_photometric(rng: np.random.Generator, config: PhotometricConfig = PhotometricConfig()) -> PhotometricParams:
    """mmseg's draws: each step on with probability 0.5, contrast first or last with 0.5; brightness
    U(-delta, delta), contrast and saturation U(range), hue an integer of [-hue_delta, hue_delta)
    (np.random.randint's half-open range, as mmseg). Always ten draws, whatever is on."""
    draws = rng.random(10)
    hue_delta = int(config.hue_delta)
    (contrast_low, contrast_high), (saturation_low, saturation_high) = config.contrast_range, config.saturation_range
    return PhotometricParams(
        brightness=float(config.brightness_delta * (2 * draws[2] - 1)) if draws[1] < 0.5 else None,
        contrast=float(contrast_low + (contrast_high - contrast_low) * draws[4]) if draws[3] < 0.5 else None,
        contrast_first=bool(draws[0] < 0.5),
        saturation=float(saturation_low + (saturation_high - saturation_low) * draws[6]) if draws[5] < 0.5 else None,
        hue=int(math.floor(hue_delta * (2 * draws[8] - 1))) if draws[7] < 0.5 else None,
    )


def apply_photometric(image: np.ndarray, params: PhotometricParams) -> np.ndarray:
    """mmseg's ``PhotoMetricDistortion`` steps on an (H, W, 3) uint8 RGB image; returns a new image.

    Order as mmseg: brightness, contrast (if first), saturation, hue, contrast (if last). Each
    per-value step is a 256-entry lookup table with mmseg's arithmetic (float32 ``x * alpha +
    beta``, clipped to [0, 255], truncated); saturation and hue share one HSV round trip where
    mmseg makes two (one rounding step fewer).
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"photometric distortion needs an (H, W, 3) uint8 image, got {image.dtype} {image.shape}")
    lut = _IDENTITY_LUT.astype(np.uint8)
    if params.brightness is not None:
        lut = _value_lut(beta=params.brightness, base=lut)
    if params.contrast is not None and params.contrast_first:
        lut = _value_lut(alpha=params.contrast, base=lut)
    out = cv2.LUT(image, lut)
    if params.saturation is not None or params.hue is not None:
        hsv_lut = np.repeat(np.arange(256, dtype=np.uint8)[:, None, None], 3, axis=2)  # (256, 1, 3)
        if params.saturation is not None:
            hsv_lut[:, 0, 1] = _value_lut(alpha=params.saturation)
        if params.hue is not None:
            hsv_lut[:180, 0, 0] = (np.arange(180) + params.hue) % 180
        hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV)
        out = cv2.cvtColor(cv2.LUT(hsv, hsv_lut), cv2.COLOR_HSV2RGB)
    if params.contrast is not None and not params.contrast_first:
        out = cv2.LUT(out, _value_lut(alpha=params.contrast))
    return out


def photometric_distortion(image: np.ndarray, rng: np.random.Generator,
                           config: PhotometricConfig = PhotometricConfig()) -> np.ndarray:
    """Draw and apply mmseg's photometric distortion (see :func:`draw_photometric`, :func:`apply_photometric`)."""
    return apply_photometric(image, draw_photometric(rng, config))


def normalize_depth(depth: np.ndarray, max_depth: float = DEFAULT_MAX_DEPTH) -> np.ndarray:
    """(H, W) depth in metres (0 = no measurement) -> (H, W) float32 ``depth / max_depth`` clipped to [0, 1]."""
    if not max_depth > 0:
        raise ValueError(f"max_depth must be positive, got {max_depth}")
    out = np.multiply(depth, np.float32(1.0 / max_depth), dtype=np.float32)
    return np.clip(out, 0.0, 1.0, out=out)


_MEAN = torch.tensor(IMAGENET_MEAN_RGB, dtype=torch.float32).view(3, 1, 1)
_INV_STD = (1.0 / torch.tensor(IMAGENET_STD_RGB, dtype=torch.float64)).float().view(3, 1, 1)


def normalize_rgb_into(out: torch.Tensor, rgb: torch.Tensor) -> None:
    """Write ImageNet-normalised RGB into ``out`` (3, H, W) float32 from (H, W, 3) uint8 ``rgb``.

    Writing straight into (a view of) the padded batch saves building and copying a float image
    per scene (collate does this; measured in scripts/bench_data.py).
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or tuple(out.shape) != (3, rgb.shape[0], rgb.shape[1]):
        raise ValueError(f"need a (3, H, W) output for an (H, W, 3) image, got {tuple(out.shape)} and "
                         f"{tuple(rgb.shape)}")
    out.copy_(rgb.permute(2, 0, 1))
    out.sub_(_MEAN).mul_(_INV_STD)


def normalize_image(rgb: np.ndarray, depth: np.ndarray, max_depth: float = DEFAULT_MAX_DEPTH) -> np.ndarray:
    """(H, W, 3) uint8 RGB and (H, W) depth (metres, 0 = none) -> (4, H, W) float32 network input.

    Channels 0-2: ImageNet-normalised RGB; channel 3: ``depth / max_depth`` clipped to [0, 1].
    (The data pipeline does the same in two halves: :func:`normalize_depth` per scene,
    :func:`normalize_rgb_into` in collate.)
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(f"need an (H, W, 3) image and an (H, W) depth, got {rgb.shape} and {depth.shape}")
    out = torch.empty((4, *depth.shape), dtype=torch.float32)
    normalize_rgb_into(out[:3], torch.from_numpy(np.ascontiguousarray(rgb)))
    out[3] = torch.from_numpy(normalize_depth(depth, max_depth))
    return out.numpy()

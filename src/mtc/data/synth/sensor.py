"""Depth-sensor model: noise growing with distance and the holes of a real structured-light sensor.

* Noise: Gaussian along the ray with ``sigma(z) = s * (0.0012 + 0.0019 (z - 0.4)^2)`` metres, the
  Kinect axial-noise model of Nguyen et al. (2012), ``s`` drawn per scene.
* No return (the pixel gets no depth point; the image keeps it):
  closer than 0.4 m or beyond a per-scene maximum range (4.5-8 m);
  glass (``no_return`` materials: windows);
  glossy surfaces (``reflective`` materials) at random, per scene rate;
  grazing angles (surface nearly parallel to the ray);
  random blobs (a smooth random field thresholded to a per-scene area fraction);
  the far side of depth discontinuities (the projector's shadow), at random.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_RANGE = 0.4
BLOB_CELL = 8  # pixels per cell of the random field that makes the holes


@dataclass(frozen=True)
class SensorModel:
    noise_scale: float
    max_range: float
    blob_fraction: float
    reflective_dropout: float
    grazing_cos: float
    edge_dropout: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "SensorModel":
        return cls(noise_scale=rng.uniform(0.7, 1.5), max_range=rng.uniform(4.5, 8.0),
                   blob_fraction=rng.uniform(0.0, 0.10), reflective_dropout=rng.uniform(0.2, 0.7),
                   grazing_cos=rng.uniform(0.05, 0.12), edge_dropout=rng.uniform(0.3, 0.8))

    def sigma(self, depth: np.ndarray) -> np.ndarray:
        """Standard deviation (metres) of the depth noise at camera depth ``depth``."""
        return self.noise_scale * (0.0012 + 0.0019 * (depth - MIN_RANGE) ** 2)


def measure_depth(depth: np.ndarray, cos_incidence: np.ndarray, reflective: np.ndarray, no_return: np.ndarray,
                  sensor: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Noisy measured depth, (H, W) float32 with 0 where the sensor got no return.

    ``depth``: true camera depth (H, W); ``cos_incidence``: |cos| of the angle between ray and
    surface normal; ``reflective``/``no_return``: (H, W) bool material flags.
    """
    height, width = depth.shape
    # Draw every random array unconditionally so the stream does not depend on the scene content.
    noise = rng.standard_normal((height, width), dtype=np.float32)
    glossy_draw = rng.random((height, width), dtype=np.float32)
    edge_draw = rng.random((height, width - 1), dtype=np.float32)
    field = rng.standard_normal((height // BLOB_CELL + 2, width // BLOB_CELL + 2))

    valid = (depth >= MIN_RANGE) & (depth <= sensor.max_range) & ~no_return
    valid &= cos_incidence >= sensor.grazing_cos
    valid &= ~(reflective & (glossy_draw < sensor.reflective_dropout))
    if sensor.blob_fraction > 0:
        threshold = np.quantile(field, 1.0 - sensor.blob_fraction)
        smooth = cv2.resize(field.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
        valid &= smooth <= threshold
    # Depth discontinuities: the farther pixel of a jumping horizontal pair is in the shadow.
    left, right = depth[:, :-1], depth[:, 1:]
    jump = (np.abs(right - left) > 0.05 * np.minimum(left, right)) & (edge_draw < sensor.edge_dropout)
    shadow = np.zeros_like(valid)
    shadow[:, :-1] |= jump & (left > right)
    shadow[:, 1:] |= jump & (right > left)
    valid &= ~shadow

    measured = depth + sensor.sigma(depth).astype(np.float32) * noise
    valid &= measured > 0
    return np.where(valid, measured, 0.0).astype(np.float32)

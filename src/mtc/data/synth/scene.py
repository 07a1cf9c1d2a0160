"""One synthetic scene: layout -> ray cast -> textures and shading -> JPEG + sensor depth -> points.

The outputs match the real ``sunrgbd_trainval`` data exactly in form: the image is what the
JPEG decodes to, each point is one measured pixel back-projected with the scene's calibration
(``pixel_to_depth``), its colour that pixel's decoded JPEG colour, and the points come in
MATLAB's column-major pixel order, as the real depth files do.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, NamedTuple

import cv2
import numpy as np

from ...checks import is_whole_number
from ...geometry import Calibration
from .appearance import ROOM_STYLES, Lighting, Material, object_materials, sample_material, texture, window_material
from .render import ROOM, RayHits, cast_scene
from .rooms import Layout, sample_layout
from .sensor import SensorModel, measure_depth

MIN_VISIBLE_FRACTION = 0.001  # of the image's pixels, for an object to be labelled
MIN_VISIBLE_PIXELS = 8
MIN_OBJECT_POINTS = 5
UNLABELLED = -2               # ``SynthScene.instance`` of objects too hidden to be labelled
# Annotation slack (metres) on the sides and the top of every labelled box. A box drawn tight around
# the exact object loses every surface that lies on one of its faces (table tops, chair backs, the
# sides of shelves and dressers) to the depth noise: half their points fall just outside, the reader
# (seg_gt, the vote targets) calls them background, and 25% of the objects' points (21% of their 2D
# GT pixels) were lost that way. With 3 cm, 98% of an object's measured points lie in its box, and the
# share of a box's points that are not its object's goes from 2.7% to 3.0% (25 scenes of seed 0).
# The bottom stays on the floor, as SUN RGB-D's annotators drew it.
LABEL_SLACK = 0.03
JPEG_QUALITY = (80, 96)       # drawn per scene, [low, high)


class SynthObject(NamedTuple):
    """A labelled object: class (or distractor) name, box ``[x, y, z, dx, dy, dz, yaw]`` (as annotated:
    :func:`labelled_box` of the object's exact box) and its 2D box ``[xmin, ymin, xmax, ymax]``: the first and last *0-based* pixel columns/rows it covers."""

    classname: str
    box: np.ndarray
    box2d: np.ndarray


@dataclass
class SynthScene:
    """A generated scene.

    ``image`` (H, W, 3) uint8 RGB, exactly what ``jpeg`` decodes to; ``points`` (N, 6) float32
    upright xyz + RGB in [0, 1]; ``depth`` (H, W) float32 measured camera depth, 0 = no return;
    ``instance`` (H, W) int16: index into ``objects``, -1 for the room, :data:`UNLABELLED` for an
    object too hidden to be labelled; ``layout``: the room, camera and every placed object.
    """

    image: np.ndarray
    points: np.ndarray
    calib: Calibration
    objects: list[SynthObject]
    jpeg: bytes
    depth: np.ndarray
    instance: np.ndarray
    layout: Layout


# Validation scenes draw from their own stream: a dataset's validation scenes are then the same
# whatever its training split's size (a learning-curve sweep compares like with like), and never any
# dataset's training scene of the same seed. A two-word key cannot equal a training scene's one word.
SPLIT_STREAMS = {"train": (), "val": (int.from_bytes(b"val", "big"),)}


def scene_rng(seed: int, index: int, split: str = "train") -> np.random.Generator:
    """The generator of scene ``index`` (counted from 1 within ``split``) of dataset ``seed``:
    independent of every other scene, so a dataset is the same whatever order or process makes
    its scenes."""
    if split not in SPLIT_STREAMS:
        raise ValueError(f"split must be one of {sorted(SPLIT_STREAMS)}, got {split!r}")
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(*SPLIT_STREAMS[split], index)))


def _as_rng(rng_or_seed) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    if isinstance(rng_or_seed, (np.random.SeedSequence, int, np.integer)) and not isinstance(rng_or_seed, bool):
        if not isinstance(rng_or_seed, np.random.SeedSequence) and rng_or_seed < 0:
            raise ValueError(f"seed must be non-negative, got {rng_or_seed}")
        return np.random.default_rng(rng_or_seed)
    raise ValueError(f"rng_or_seed must be a numpy Generator, SeedSequence or int, got {type(rng_or_seed).__name__}")


def _check_size(height: int, width: int) -> None:
    for name, value in (("height", height), ("width", width)):
        if not is_whole_number(value, 16):
            raise ValueError(f"{name} must be an integer >= 16 pixels, got {value!r}")


# -- materials -------------------------------------------------------------------------------
def _wall_features(rng: np.random.Generator, room_box: np.ndarray) -> list[tuple[int, np.ndarray, Material]]:
    """Windows (glass: no depth), doors and pictures as (face, [s0, s1, z0, z1], material) on the
    side and far walls; ``s`` runs along the wall in the room frame, ``z`` is room-frame height."""
    floor = -room_box[5] / 2
    features = []
    kinds = ["window"] * int(rng.integers(0, 3)) + ["door"] * int(rng.random() < 0.4) \
        + ["picture"] * int(rng.integers(0, 3))
    for kind in kinds:
        face = int(rng.choice([0, 1, 2]))
        extent = room_box[4] if face < 2 else room_box[3]  # walls at +-x run along y, and vice versa
        if kind == "window":
            w, h, z0 = rng.uniform(0.8, 1.6), rng.uniform(1.0, 1.5), floor + rng.uniform(0.8, 1.0)
            material = window_material(rng)
        elif kind == "door":
            w, h, z0 = rng.uniform(0.8, 0.95), rng.uniform(2.0, 2.1), floor
            material = sample_material(ROOM_STYLES["door"], rng)
        else:
            w, h = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.8)
            z0 = floor + rng.uniform(1.4, 1.8) - h / 2
            material = sample_material(ROOM_STYLES["picture"], rng)
        s0 = rng.uniform(-extent / 2, extent / 2 - w)
        features.append((face, np.array([s0, s0 + w, z0, z0 + h]), material))
    return features


def _material_map(rng: np.random.Generator, layout: Layout, hits: RayHits) -> tuple[np.ndarray, list[Material]]:
    """(H, W) index into the returned list of materials, for every pixel."""
    materials: list[Material] = []
    part_material = []
    for obj in layout.objects:
        slots = object_materials(obj.classname, rng)
        base = len(materials)
        names = list(slots)
        materials.extend(slots.values())
        part_material.extend(base + names.index(slot if slot in slots else "main") for slot in obj.part_slots)

    wall = sample_material(ROOM_STYLES["wall"], rng)
    accent_wall = sample_material(ROOM_STYLES["wall"], rng) if rng.random() < 0.3 else wall
    # Floor patterns vary across the floor plane: the pattern axis is x (see appearance.texture).
    floor_style = ROOM_STYLES["glossy_floor" if rng.random() < 0.2 else "floor"]
    floor = dataclasses.replace(sample_material(floor_style, rng), axis=0)
    ceiling = sample_material(ROOM_STYLES["ceiling"], rng)
    accent_face = int(rng.integers(3))
    room_start = len(materials)
    face_materials = [wall, wall, wall, wall, ceiling, floor]
    face_materials[accent_face] = accent_wall
    materials.extend(face_materials)

    part = hits.part
    index = np.where(part >= 0, np.asarray(part_material + [0], np.int16)[np.maximum(part, 0)],
                     (room_start + hits.room_face).astype(np.int16))
    for face, (s0, s1, z0, z1), material in _wall_features(rng, layout.room_box):
        along = hits.local[..., 1] if face < 2 else hits.local[..., 0]
        z = hits.local[..., 2]
        on = (part == ROOM) & (hits.room_face == face) & (along >= s0) & (along <= s1) & (z >= z0) & (z <= z1)
        materials.append(material)
        index[on] = len(materials) - 1
    return index, materials


def _albedo(index: np.ndarray, materials: list[Material], local: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 albedo: every pixel gets its material's texture at its hit point."""
    flat = index.ravel()
    # Plain materials need no per-pixel work: fill every pixel with its base colour first.
    albedo = np.array([m.colour for m in materials], dtype=np.float32)[flat]
    textured = [m for m, material in enumerate(materials) if not material.uniform]
    if textured:
        order = np.argsort(flat, kind="stable")  # int16 keys: a radix sort
        bounds = np.searchsorted(flat[order], np.arange(len(materials) + 1))
        points = local.reshape(-1, 3)
        for m in textured:
            pixels = order[bounds[m]:bounds[m + 1]]
            if len(pixels):
                albedo[pixels] = texture(materials[m], points.take(pixels, axis=0))
    return albedo.reshape(*index.shape, 3)


# -- image -----------------------------------------------------------------------------------
def _shade(rng: np.random.Generator, albedo: np.ndarray, emissive: np.ndarray, hits: RayHits) -> np.ndarray:
    """Lit, white-balanced, vignetted, noisy RGB in [0, 1]."""
    lighting = Lighting.sample(rng)
    height, width = emissive.shape
    lit = lighting.shade(hits.normal_dot(lighting.direction), hits.cos_incidence)
    brightness = np.where(emissive, np.float32(1.0), lit)
    rows = ((np.arange(height, dtype=np.float32) - height / 2) / (height / 2)) ** 2
    cols = ((np.arange(width, dtype=np.float32) - width / 2) / (width / 2)) ** 2
    brightness *= (1 - np.float32(lighting.vignetting / 2) * (rows[:, None] + cols[None, :])) \
        * np.float32(lighting.exposure)
    rgb = albedo * brightness[..., None] * lighting.tint.astype(np.float32)
    # Zero-mean uniform noise of std `lighting.noise` (cheaper to draw than Gaussian).
    rgb += np.float32(lighting.noise * np.sqrt(12)) * (rng.random(rgb.shape, dtype=np.float32) - np.float32(0.5))
    return np.clip(rgb, 0.0, 1.0, out=rgb)


def _jpeg(rng: np.random.Generator, rgb: np.ndarray) -> tuple[bytes, np.ndarray]:
    quality = int(rng.integers(*JPEG_QUALITY))
    bgr = np.ascontiguousarray((rgb[..., ::-1] * 255 + 0.5).astype(np.uint8))
    ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV failed to encode the synthetic image as JPEG")
    decoded = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
    return encoded.tobytes(), np.ascontiguousarray(decoded[..., ::-1])


# -- points and labels -----------------------------------------------------------------------
def _points(depth: np.ndarray, image: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """One point per measured pixel, in MATLAB's column-major pixel order like the real files.

    ``rays`` are ``pixel_to_depth`` at unit depth (:func:`~mtc.data.synth.render.pixel_rays`);
    back-projection is linear in depth, so a point is its pixel's ray times the measured depth.
    """
    height, width = depth.shape
    column_major = np.flatnonzero(depth.T > 0)                     # index = col * H + row
    pixels = (column_major % height) * width + column_major // height  # row-major flat index
    points = np.empty((len(pixels), 6), dtype=np.float32)
    points[:, :3] = rays.reshape(-1, 3).take(pixels, axis=0) * depth.ravel().take(pixels)[:, None]
    points[:, 3:] = image.reshape(-1, 3).take(pixels, axis=0) / np.float32(255.0)
    return points


def _label_objects(layout: Layout, owner: np.ndarray, depth: np.ndarray) -> tuple[list[SynthObject], np.ndarray]:
    """Objects visible enough to be labelled, and the (H, W) instance map that indexes them."""
    height, width = owner.shape
    min_pixels = max(MIN_VISIBLE_PIXELS, int(MIN_VISIBLE_FRACTION * height * width))
    instance = np.full(owner.shape, -1, dtype=np.int16)
    objects: list[SynthObject] = []
    for k, obj in enumerate(layout.objects):
        mask = owner == k
        if not mask.any():
            continue
        if mask.sum() < min_pixels or (depth[mask] > 0).sum() < MIN_OBJECT_POINTS:
            instance[mask] = UNLABELLED
            continue
        rows = np.flatnonzero(mask.any(1))
        cols = np.flatnonzero(mask.any(0))
        instance[mask] = len(objects)
        box2d = np.array([cols[0], rows[0], cols[-1], rows[-1]], dtype=np.float64)
        objects.append(SynthObject(obj.classname, labelled_box(obj.box), box2d))
    return objects, instance


def labelled_box(box: np.ndarray) -> np.ndarray:
    """The annotated box of an object whose exact box is ``box``: LABEL_SLACK wider on each side and
    higher at the top, the bottom face and the centre's ground position unchanged."""
    labelled = np.array(box, dtype=np.float64)
    labelled[3:5] += 2 * LABEL_SLACK
    labelled[5] += LABEL_SLACK
    labelled[2] += LABEL_SLACK / 2
    return labelled


def generate_scene(rng_or_seed, height: int = 240, width: int = 320) -> SynthScene:
    """Generate one scene. ``rng_or_seed``: a numpy Generator (consumed), a SeedSequence or an int.

    Use :func:`scene_rng` for scene ``index`` of a dataset seed.
    """
    _check_size(height, width)
    return _generate(_as_rng(rng_or_seed), height, width)


def _generate(rng: np.random.Generator, height: int, width: int,
              stage_done: Callable[[str], None] | None = None) -> SynthScene:
    """The pipeline; ``stage_done(name)`` is called after each stage (``scripts/bench_synth.py`` times them)."""
    done = stage_done or (lambda name: None)
    layout = sample_layout(rng, height, width)
    done("layout")
    hits = cast_scene(layout, height, width)
    done("ray cast")
    index, materials = _material_map(rng, layout, hits)
    done("material map")
    albedo = _albedo(index, materials, hits.local)
    done("textures")
    flags = np.array([[m.emissive, m.reflective, m.no_return] for m in materials], dtype=bool)[index]
    rgb = _shade(rng, albedo, flags[..., 0], hits)
    done("shading")
    jpeg, image = _jpeg(rng, rgb)
    done("jpeg")
    depth = measure_depth(hits.depth, hits.cos_incidence, flags[..., 1], flags[..., 2], SensorModel.sample(rng), rng)
    done("sensor")
    points = _points(depth, image, hits.rays)
    done("points")
    objects, instance = _label_objects(layout, hits.owner, depth)
    done("labels")
    return SynthScene(image=image, points=points, calib=layout.calib, objects=objects, jpeg=jpeg,
                      depth=depth, instance=instance, layout=layout)

"""Room, camera and object layout of one synthetic scene.

The camera sits at the origin of the upright depth frame, as in SUN RGB-D (the depth points are
the camera's, gravity-aligned by Rtilt). The room is a box (floor, four walls, ceiling) seen from
inside: ``room_box = [x, y, z, width, length, height, yaw]`` in the project's box convention,
the floor at ``z - height / 2``. Its yaw is within +-35 degrees of the camera's viewing
direction (+y) and the camera stands near its back wall, looking in.

Objects stand on the floor, inside the room, clear of the camera, with their centre in view,
and never interpenetrate: candidate placements are rejected with an exact separating-axis test
of the bird's-eye-view rectangles (all objects stand on the floor, so disjoint footprints are
disjoint solids), grown by :data:`CLEARANCE`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ...geometry import (Calibration, box_corners, depth_to_pixel, enlarge_boxes, from_box_frame, rotation_z,
                         to_box_frame)
from ..classes import CLASS_NAMES
from .objects import DISTRACTOR_NAMES, WALL_PROBABILITY, build_parts, footprint_area, sample_size

# SUN RGB-D's Kinect v2 intrinsics: f = 529.5 px at 730 px wide; we scale f with the width.
SUNRGBD_FOCAL = 529.5
SUNRGBD_WIDTH = 730
CLEARANCE = 0.05          # metres between any two object footprints
WALL_MARGIN = 0.02        # metres between an object and a wall
CAMERA_CLEARANCE = 0.5    # metres between the camera and any object footprint
MIN_OBJECT_DEPTH = 0.8    # an object's centre is at least this far in front of the camera
MIN_OBJECTS, MAX_OBJECTS = 2, 8       # evaluated objects per scene
MAX_DISTRACTORS = 3
PLACEMENT_TRIES = 40


@dataclass(frozen=True)
class PlacedObject:
    """An object in the scene: its tight box (project convention) and its parts.

    ``part_bounds`` (P, 6) are ``[x0, y0, z0, x1, y1, z1]`` in the object's box frame;
    ``part_slots`` name each part's material slot.
    """

    classname: str
    box: np.ndarray
    part_bounds: np.ndarray
    part_slots: tuple[str, ...]


@dataclass(frozen=True)
class Layout:
    """A scene before rendering: camera calibration, room box and placed objects."""

    calib: Calibration
    room_box: np.ndarray
    objects: tuple[PlacedObject, ...]

    @property
    def floor_z(self) -> float:
        return float(self.room_box[2] - self.room_box[5] / 2)


def sample_calibration(rng: np.random.Generator, height: int, width: int) -> Calibration:
    """A tilted camera: pitch 3-14 degrees down, roll within +-4 degrees, no yaw (like SUN RGB-D's
    Rtilt, a rotation about a horizontal axis); focal length scaled from SUN RGB-D's by the width.
    """
    focal = SUNRGBD_FOCAL * width / SUNRGBD_WIDTH * rng.uniform(0.97, 1.03)
    # K gives MATLAB's 1-based pixels, whose image centre is (n + 1) / 2.
    cx = (width + 1) / 2 + rng.uniform(-0.02, 0.02) * width
    cy = (height + 1) / 2 + rng.uniform(-0.02, 0.02) * height
    K = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])
    pitch = math.radians(rng.uniform(3.0, 14.0))
    roll = math.radians(rng.uniform(-4.0, 4.0))
    # Rotating the viewing direction (+y) about +x by -pitch points it down.
    Rtilt = Rotation.from_rotvec([-pitch, roll, 0.0]).as_matrix()
    return Calibration(Rtilt=Rtilt, K=K)


def sample_room(rng: np.random.Generator) -> np.ndarray:
    """The room box around the camera (origin): 3-6 m wide, 3.5-7 m long, 2.5-3.2 m high."""
    camera_height = rng.uniform(1.0, 1.6)
    room_height = rng.uniform(2.5, 3.2)
    width, length = rng.uniform(3.0, 6.0), rng.uniform(3.5, 7.0)
    yaw = math.radians(rng.uniform(-35.0, 35.0))
    # Camera position in the room frame: near the back wall (-y), roughly centred.
    camera_local = np.array([rng.uniform(-0.3, 0.3) * width, -length / 2 + rng.uniform(0.3, 1.0), 0.0])
    centre = -(rotation_z(np.array([yaw]))[0] @ camera_local)  # the camera is the world origin
    return np.array([centre[0], centre[1], -camera_height + room_height / 2, width, length, room_height, yaw])


def _edge_normals(yaw: np.ndarray) -> np.ndarray:
    """(...,) yaw -> (..., 2, 2): a BEV rectangle's two edge normals (heading, across)."""
    cos, sin = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([cos, sin], -1), np.stack([-sin, cos], -1)], -2)


def _rectangles_overlap(corners_a: np.ndarray, normals_a: np.ndarray, corners_b: np.ndarray,
                        normals_b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quadrilaterals: (A, 4, 2) corners and (A, 2, 2) edge normals
    vs (B, ...) -> (A, B) bool, True where no edge normal of either separates them."""
    axes = np.concatenate(np.broadcast_arrays(normals_a[:, None], normals_b[None, :]), 2)   # (A, B, 4, 2)
    project_a = np.einsum("abkd,acd->abkc", axes, corners_a)                                 # (A, B, 4, 4)
    project_b = np.einsum("abkd,bcd->abkc", axes, corners_b)
    separated = (project_a.max(-1) < project_b.min(-1)) | (project_b.max(-1) < project_a.min(-1))
    return ~separated.any(-1)


def bev_overlaps(boxes_a: np.ndarray, boxes_b: np.ndarray, clearance: float = 0.0) -> np.ndarray:
    """Exact separating-axis test of bird's-eye-view rectangles: (A, 7) x (B, 7) -> (A, B) bool.

    Each rectangle is grown by ``clearance / 2`` on every side first, so ``False`` means the
    footprints are at least ``clearance`` apart along some axis. Touching counts as overlapping.
    """
    boxes_a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 7)
    boxes_b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 7)
    if len(boxes_a) == 0 or len(boxes_b) == 0:
        return np.zeros((len(boxes_a), len(boxes_b)), dtype=bool)
    grown = enlarge_boxes(np.concatenate([boxes_a, boxes_b]), margin=clearance / 2)
    corners = box_corners(grown)[:, :4, :2]
    normals = _edge_normals(grown[:, 6])
    count = len(boxes_a)
    return _rectangles_overlap(corners[:count], normals[:count], corners[count:], normals[count:])


def _static_checks(boxes: np.ndarray, room_box: np.ndarray, calib: Calibration, height: int, width: int
                   ) -> np.ndarray:
    """(T, 7) candidate boxes -> (T,) bool: inside the room, clear of the camera, centre in view."""
    local = to_box_frame(box_corners(boxes)[:, :4], room_box)                       # (T, 4, 3) room frame
    inside = ((np.abs(local[..., 0]) <= room_box[3] / 2 - WALL_MARGIN)
              & (np.abs(local[..., 1]) <= room_box[4] / 2 - WALL_MARGIN)).all(1)
    camera = to_box_frame(np.zeros((len(boxes), 1, 3)), boxes)[:, 0, :2]            # camera in each box frame
    outside = np.maximum(np.abs(camera) - boxes[:, 3:5] / 2, 0.0)
    clear = np.hypot(outside[:, 0], outside[:, 1]) >= CAMERA_CLEARANCE
    uv, depth = calib.depth_to_pixel(boxes[:, :3])
    in_view = (depth >= MIN_OBJECT_DEPTH) & (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1) \
        & (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
    return inside & clear & in_view


def _candidate_poses(rng: np.random.Generator, classname: str, size: np.ndarray, room_box: np.ndarray,
                     half_fov: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` (BEV centre (T, 2), yaw (T,)) to try: back against a side or far wall, or free-standing in view."""
    room_yaw = float(room_box[6])
    width, length = room_box[3], room_box[4]
    against_wall = rng.random(count) < WALL_PROBABILITY[classname]
    # Against a wall: its heading points into the room, its back is `gap` from the wall.
    gap = rng.uniform(0.03, 0.10, count)
    wall = rng.integers(3, size=count)                 # 0 far (+y), 1 right (+x), 2 left (-x)
    along = rng.uniform(-0.5, 0.5, count)
    back_to_centre = gap + size[0] / 2
    local_x = np.where(wall == 0, along * width, np.where(wall == 1, width / 2 - back_to_centre,
                                                          -width / 2 + back_to_centre))
    local_y = np.where(wall == 0, length / 2 - back_to_centre, along * length)
    heading = np.where(wall == 0, -math.pi / 2, np.where(wall == 1, math.pi, 0.0))
    wall_centre = from_box_frame(np.stack([local_x, local_y, np.zeros(count)], -1), room_box)[:, :2]
    wall_yaw = room_yaw + heading + np.radians(rng.normal(0.0, 2.0, count))
    # Free-standing: anywhere in the horizontal field of view, often aligned with the room.
    azimuth = rng.uniform(-half_fov, half_fov, count)
    distance = rng.uniform(1.0, 6.0, count)
    free_centre = distance[:, None] * np.stack([np.sin(azimuth), np.cos(azimuth)], -1)
    aligned = rng.random(count) < 0.5
    free_yaw = np.where(aligned, room_yaw + rng.integers(4, size=count) * math.pi / 2
                        + np.radians(rng.normal(0.0, 4.0, count)), rng.uniform(-math.pi, math.pi, count))
    centre = np.where(against_wall[:, None], wall_centre, free_centre)
    yaw = np.where(against_wall, wall_yaw, free_yaw)
    return centre, np.remainder(yaw + math.pi, 2 * math.pi) - math.pi


def place_objects(rng: np.random.Generator, names: list[str], room_box: np.ndarray, calib: Calibration,
                  height: int, width: int) -> list[PlacedObject]:
    """Place as many of ``names`` as fit (largest footprint first): each object gets the first of
    its :data:`PLACEMENT_TRIES` candidate poses that passes every test, or is left out.

    The tests that do not depend on other objects run on all candidates at once; only the
    overlap test with the objects placed so far is sequential.
    """
    floor_z = room_box[2] - room_box[5] / 2
    half_fov = math.atan2(width / 2, calib.K[0, 0])
    sized = [(name, sample_size(name, rng)) for name in names]
    sized.sort(key=lambda item: -footprint_area(item[1]))
    if not sized:
        return []
    parts, candidates = [], []
    for name, size in sized:
        parts.append(build_parts(name, size, rng))
        centre, yaw = _candidate_poses(rng, name, size, room_box, half_fov, PLACEMENT_TRIES)
        candidates.append(np.concatenate([centre, np.full((PLACEMENT_TRIES, 1), floor_z + size[2] / 2),
                                          np.broadcast_to(size, (PLACEMENT_TRIES, 3)), yaw[:, None]], 1))
    boxes = np.concatenate(candidates)                                              # (objects * tries, 7)
    valid = _static_checks(boxes, room_box, calib, height, width).reshape(len(sized), PLACEMENT_TRIES)
    grown = enlarge_boxes(boxes, margin=CLEARANCE / 2)
    corners = box_corners(grown)[:, :4, :2].reshape(len(sized), PLACEMENT_TRIES, 4, 2)
    normals = _edge_normals(grown[:, 6]).reshape(len(sized), PLACEMENT_TRIES, 2, 2)

    placed: list[PlacedObject] = []
    placed_corners, placed_normals = np.zeros((0, 4, 2)), np.zeros((0, 2, 2))
    for i, (name, _) in enumerate(sized):
        ok = valid[i].copy()
        if len(placed) and ok.any():
            ok &= ~_rectangles_overlap(corners[i], normals[i], placed_corners, placed_normals).any(1)
        if not ok.any():
            continue
        choice = int(ok.argmax())
        bounds, slots = parts[i]
        placed.append(PlacedObject(name, boxes[i * PLACEMENT_TRIES + choice], bounds, tuple(slots)))
        placed_corners = np.concatenate([placed_corners, corners[i, choice][None]])
        placed_normals = np.concatenate([placed_normals, normals[i, choice][None]])
    return placed


def sample_layout(rng: np.random.Generator, height: int, width: int) -> Layout:
    """Camera, room and 2-8 evaluated objects (uniform over CLASS_NAMES) plus 0-3 distractors.

    A room too small for its first two objects is drawn again, so every scene has at least
    MIN_OBJECTS evaluated objects placed (before visibility is known).
    """
    for _ in range(100):
        calib = sample_calibration(rng, height, width)
        room_box = sample_room(rng)
        count = int(rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1))
        names = [CLASS_NAMES[i] for i in rng.integers(len(CLASS_NAMES), size=count)]
        names += [DISTRACTOR_NAMES[i] for i in rng.integers(len(DISTRACTOR_NAMES),
                                                            size=int(rng.integers(MAX_DISTRACTORS + 1)))]
        objects = place_objects(rng, names, room_box, calib, height, width)
        if sum(o.classname in CLASS_NAMES for o in objects) >= MIN_OBJECTS:
            return Layout(calib=calib, room_box=room_box, objects=tuple(objects))
    raise RuntimeError("could not place two objects in 100 rooms: the layout parameters are inconsistent")


def part_boxes(objects: tuple[PlacedObject, ...] | list[PlacedObject]) -> tuple[np.ndarray, np.ndarray]:
    """World boxes (project convention) of all parts, (P, 7), and each part's object index (P,)."""
    if not objects:
        return np.zeros((0, 7)), np.zeros(0, dtype=np.int64)
    bounds = np.concatenate([obj.part_bounds for obj in objects])
    owners = np.concatenate([np.full(len(obj.part_bounds), index) for index, obj in enumerate(objects)])
    owner_boxes = np.stack([obj.box for obj in objects])[owners]
    low, high = bounds[:, :3], bounds[:, 3:]
    centres = from_box_frame(((low + high) / 2)[:, None], owner_boxes)[:, 0]
    return np.concatenate([centres, high - low, owner_boxes[:, 6:7]], 1), owners


def projected_rect(boxes: np.ndarray, calib: Calibration, height: int, width: int) -> np.ndarray:
    """(P, 7) boxes -> (P, 4) int ``[row0, row1, col0, col1)`` holding every pixel whose centre
    sees the box: the image rectangle of the projected corners (a convex box projects inside the
    hull of its corners), or the whole image when a corner is behind the camera.
    """
    corners = box_corners(boxes)                                           # (P, 8, 3)
    uv, depth = depth_to_pixel(corners.reshape(-1, 3), calib.Rtilt, calib.K)
    uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
    low = np.floor(uv.min(1)).astype(np.int64)
    high = np.ceil(uv.max(1)).astype(np.int64) + 1
    rect = np.stack([np.clip(low[:, 1], 0, height), np.clip(high[:, 1], 0, height),
                     np.clip(low[:, 0], 0, width), np.clip(high[:, 0], 0, width)], 1)
    behind = (depth <= 1e-3).any(1)
    rect[behind] = (0, height, 0, width)
    return rect

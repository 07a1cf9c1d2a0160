"""Ray casting of a synthetic layout: per pixel, the nearest surface, its normal and coordinates.

Every pixel's ray leaves the camera (the origin of the upright depth frame) along
``pixel_to_depth(uv, 1)``, so the ray parameter *is* the camera depth (distance along the
optical axis) that a depth sensor measures. Rays are intersected with

* the room, a box seen from inside: the nearest *exit* face (wall, floor or ceiling);
* every object part, a box axis-aligned in its object's frame: the slab method's entry distance.

Back-projection at unit depth is linear in the homogeneous pixel ``(u, v, 1)``, and so is the
rotation into a box frame; :func:`ray_matrix` and :func:`frame_rotation` read those 3x3 maps off
:mod:`mtc.geometry` (so its pixel and frame conventions hold exactly) and rays are then
evaluated per axis by broadcasting a row and a column -- no per-pixel projection calls.

Parts are z-buffered one by one over the image rectangle that can see them (see
:func:`mtc.data.synth.rooms.projected_rect`), which keeps the work near the covered area rather
than pixels x parts. All loops are over objects and parts, never over pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry import Calibration, pixel_to_depth, to_box_frame
from .rooms import Layout, part_boxes, projected_rect

ROOM = -1  # ``RayHits.part`` of pixels that see the room


@dataclass
class RayHits:
    """What each pixel sees; all per-pixel arrays are (H, W[, 3]) float32 or integer.

    ``depth``: camera depth of the hit (metres). ``part``: index of the hit part in
    :func:`~mtc.data.synth.rooms.part_boxes` order, or :data:`ROOM`. ``owner``: the part's object
    index, -1 for the room. ``room_face``: 0/1 +x/-x wall, 2/3 +y/-y wall, 4 ceiling, 5 floor
    (valid where ``part == ROOM``). ``local``: hit point in the hit object's box frame (the room's
    frame for the room), for solid textures. ``rays``: unit-depth ray directions.
    ``cos_incidence``: |cos| of the angle between ray and surface normal.

    Normals are kept factored: ``normal_table`` (S, 3) holds the unit world normals of every
    (surface, box axis) pair, ``normal_index`` (H, W) picks one per pixel and ``facing`` (H, W)
    (+-1) turns it towards the camera; :meth:`normals` assembles them.
    """

    depth: np.ndarray
    part: np.ndarray
    owner: np.ndarray
    room_face: np.ndarray
    local: np.ndarray
    rays: np.ndarray
    normal_table: np.ndarray
    normal_index: np.ndarray
    facing: np.ndarray
    cos_incidence: np.ndarray

    def normals(self) -> np.ndarray:
        """(H, W, 3) unit world normals, facing the camera."""
        return self.normal_table[self.normal_index] * self.facing[..., None]

    def normal_dot(self, direction: np.ndarray) -> np.ndarray:
        """(H, W) dot product of every pixel's (camera-facing) normal with a world ``direction``."""
        return (self.normal_table @ np.asarray(direction, np.float32)).take(self.normal_index) * self.facing


def ray_matrix(calib: Calibration) -> np.ndarray:
    """3x3 ``A`` with ``pixel_to_depth((u, v), 1) == A @ (u, v, 1)`` for 0-based pixels."""
    corners = pixel_to_depth(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.ones(3), calib.Rtilt, calib.K)
    return np.stack([corners[1] - corners[0], corners[2] - corners[0], corners[0]], 1)


def frame_rotation(boxes: np.ndarray) -> np.ndarray:
    """(..., 7) boxes -> (..., 3, 3) ``Q`` with ``to_box_frame`` of a *direction* ``d`` equal to ``d @ Q``."""
    rotation_only = np.array(boxes, dtype=np.float64)
    rotation_only[..., :3] = 0.0
    return to_box_frame(np.broadcast_to(np.eye(3), (*rotation_only.shape[:-1], 3, 3)).copy(), rotation_only)


def _camera_in_frame(boxes: np.ndarray) -> np.ndarray:
    """(..., 7) boxes -> (..., 3) the camera (the origin) in each box's frame."""
    boxes = np.asarray(boxes, dtype=np.float64)
    return to_box_frame(np.zeros((*boxes.shape[:-1], 1, 3)), boxes)[..., 0, :]


def _ray_components(matrix: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> list[np.ndarray]:
    """The three (h, w) float32 components of ``matrix @ (u, v, 1)`` over a pixel window."""
    m = np.asarray(matrix, dtype=np.float32)
    rows, cols = rows.astype(np.float32), cols.astype(np.float32)
    return [m[k, 0] * cols[None, :] + (m[k, 1] * rows[:, None] + m[k, 2]) for k in range(3)]


def pixel_rays(calib: Calibration, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float32 upright directions through every pixel centre, scaled to unit camera depth."""
    return np.stack(_ray_components(ray_matrix(calib), np.arange(height), np.arange(width)), -1)


def cast_room(calib: Calibration, room_box: np.ndarray, height: int, width: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exit of every ray from the room box (the camera is inside).

    Returns (H, W) depth, (H, W) int8 face (see :class:`RayHits`) and (H, W, 3) room-frame hit points.
    """
    origin = _camera_in_frame(room_box).astype(np.float32)
    direction = _ray_components(frame_rotation(room_box).T @ ray_matrix(calib), np.arange(height), np.arange(width))
    half = (np.asarray(room_box[3:6]) / 2).astype(np.float32)
    depth = np.full((height, width), np.inf, dtype=np.float32)
    face = np.zeros((height, width), dtype=np.int8)
    for axis in range(3):
        d = direction[axis]
        positive = d > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            exit_ = np.where(positive, half[axis] - origin[axis], -half[axis] - origin[axis]) / d
        # A ray parallel to these faces (d == 0) never leaves through them: its quotient is -inf
        # (negative numerator / 0), which must not win the minimum.
        exit_ = np.where(d == 0, np.inf, exit_)
        nearer = exit_ < depth
        depth = np.where(nearer, exit_, depth)
        face = np.where(nearer, np.where(positive, 2 * axis, 2 * axis + 1), face).astype(np.int8)
    local = np.stack([origin[k] + depth * direction[k] for k in range(3)], -1)
    return depth, face, local


def cast_scene(layout: Layout, height: int, width: int) -> RayHits:
    """Ray cast the room and every object part of ``layout`` at ``height`` x ``width``."""
    calib = layout.calib
    rays = pixel_rays(calib, height, width)
    depth, room_face, local = cast_room(calib, layout.room_box, height, width)
    part = np.full((height, width), ROOM, dtype=np.int32)
    entry_axis = np.zeros((height, width), dtype=np.int8)

    boxes, owners = part_boxes(layout.objects)
    if layout.objects:
        rects = projected_rect(boxes, calib, height, width)
        object_boxes = np.stack([obj.box for obj in layout.objects])
        matrices = np.swapaxes(frame_rotation(object_boxes), -1, -2) @ ray_matrix(calib)
        origins = _camera_in_frame(object_boxes).astype(np.float32)
    first_part = 0
    for index, obj in enumerate(layout.objects):
        count = len(obj.part_bounds)
        _cast_object(origins[index], obj.part_bounds.astype(np.float32), rects[first_part:first_part + count],
                     first_part, matrices[index], depth, part, entry_axis, local)
        first_part += count

    is_part = part >= 0
    owner = np.where(is_part, owners.astype(np.int32).take(np.maximum(part, 0)), -1) if len(owners) \
        else np.full(part.shape, -1, dtype=np.int32)
    # Surface s (parts, then the room as surface len(boxes)) and box-frame axis a -> row 3 s + a.
    normal_table = _axis_normals(np.append(boxes[:, 6], layout.room_box[6]))
    axis = np.where(is_part, entry_axis, room_face // 2)
    normal_index = np.where(is_part, part, len(boxes)) * 3 + axis
    ray_dot = sum(normal_table[:, k].take(normal_index) * rays[..., k] for k in range(3))
    facing = np.where(ray_dot > 0, np.float32(-1), np.float32(1))
    cos_incidence = np.abs(ray_dot) / np.sqrt(np.einsum("hwk,hwk->hw", rays, rays))
    return RayHits(depth=depth, part=part, owner=owner, room_face=room_face, local=local, rays=rays,
                   normal_table=normal_table, normal_index=normal_index, facing=facing,
                   cos_incidence=cos_incidence)


def _axis_normals(yaw: np.ndarray) -> np.ndarray:
    """(S,) yaws -> (3 S, 3) float32: row 3 s + a is the world direction of box-frame axis a
    (0 heading, 1 across, 2 up) of a box with yaw ``yaw[s]``: the normal of its faces across a."""
    cos, sin = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(cos), np.ones_like(cos)
    table = np.stack([np.stack([cos, sin, zero], -1), np.stack([-sin, cos, zero], -1),
                      np.stack([zero, zero, one], -1)], 1)
    return table.reshape(-1, 3).astype(np.float32)


def _cast_object(origin: np.ndarray, part_bounds: np.ndarray, rects: np.ndarray, first_part: int, matrix: np.ndarray,
                 depth: np.ndarray, part: np.ndarray, entry_axis: np.ndarray, local: np.ndarray) -> None:
    """Z-buffer one object's parts into ``depth``/``part``/``entry_axis``/``local`` (in place).

    ``origin`` is the camera and ``matrix`` maps ``(u, v, 1)`` to ray directions, both in the
    object's frame. Slab method: a ray ``o + t d`` is inside ``low_k <= x_k <= high_k`` for t
    between ``(low_k - o_k) / d_k`` and
    ``(high_k - o_k) / d_k``; it enters the part at the largest of the three slab entries and
    hits it if that comes before the smallest exit.
    """
    r0, c0 = rects[:, 0].min(), rects[:, 2].min()
    r1, c1 = rects[:, 1].max(), rects[:, 3].max()
    if r1 <= r0 or c1 <= c0:
        return
    direction = _ray_components(matrix, np.arange(r0, r1), np.arange(c0, c1))
    with np.errstate(divide="ignore"):
        inverse = [1.0 / d for d in direction]
    for k, (pr0, pr1, pc0, pc1) in enumerate(rects):
        if pr1 <= pr0 or pc1 <= pc0:
            continue
        sub = (slice(pr0 - r0, pr1 - r0), slice(pc0 - c0, pc1 - c0))
        entries, t_near, t_far = [], None, None
        with np.errstate(invalid="ignore"):
            for axis in range(3):
                inv = inverse[axis][sub]
                t_low = (part_bounds[k, axis] - origin[axis]) * inv
                t_high = (part_bounds[k, axis + 3] - origin[axis]) * inv
                entry, exit_ = np.minimum(t_low, t_high), np.maximum(t_low, t_high)
                entries.append(entry)
                t_near = entry if t_near is None else np.maximum(t_near, entry)
                t_far = exit_ if t_far is None else np.minimum(t_far, exit_)
        target = (slice(pr0, pr1), slice(pc0, pc1))
        hit = (t_near <= t_far) & (t_near > 0) & (t_near < depth[target])
        if not hit.any():
            continue
        t_hit = t_near[hit]
        depth[target][hit] = t_hit
        part[target][hit] = first_part + k
        entry_axis[target][hit] = np.where(entries[0][hit] == t_hit, 0, np.where(entries[1][hit] == t_hit, 1, 2))
        local[target][hit] = origin + t_hit[:, None] * np.stack([d[sub][hit] for d in direction], -1)


def cast_scene_reference(layout: Layout, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Slow, independent reference of :func:`cast_scene`: (H, W) depth and part index.

    Every pixel against every part (as a world box) and the room, with rays and frames from
    :mod:`mtc.geometry` point by point: no linear-ray shortcut, no image-rectangle culling, no
    z-buffer. For tests and as the benchmark's baseline.
    """
    rows, cols = np.mgrid[0:height, 0:width]
    uv = np.stack([cols.ravel(), rows.ravel()], -1).astype(np.float64)
    rays = pixel_to_depth(uv, np.ones(len(uv)), layout.calib.Rtilt, layout.calib.K)
    boxes, _ = part_boxes(layout.objects)
    best = np.full(len(rays), np.inf)
    best_part = np.full(len(rays), ROOM)

    def slabs(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        origin = to_box_frame(np.zeros((1, 3)), box)[0]
        direction = to_box_frame(rays, box) - origin   # the frame map is affine: subtract the origin's image
        half = box[3:6] / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - origin) / direction, (half - origin) / direction
        return np.minimum(t1, t2), np.maximum(t1, t2)

    for index, box in enumerate(boxes):
        entry, exit_ = slabs(box)
        near, far = np.nanmax(entry, 1), np.nanmin(exit_, 1)
        hit = (near <= far) & (near > 0) & (near < best)
        best[hit], best_part[hit] = near[hit], index
    room = np.nanmin(slabs(np.asarray(layout.room_box, dtype=np.float64))[1], 1)
    wall = room < best
    best[wall], best_part[wall] = room[wall], ROOM
    return best.reshape(height, width), best_part.reshape(height, width)


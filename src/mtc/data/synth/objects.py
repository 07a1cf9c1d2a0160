"""Object shapes of the synthetic scenes: size distributions and part builders.

Every object is a union of *parts*, boxes that are axis-aligned in the object's own box frame
(x along the heading = the object's front, y across, z up; origin at the box centre; see
:mod:`mtc.geometry.boxes`). The parts of an object span its labelled box exactly, so the label
is the tight 3D box of what is rendered (``tests/test_synth.py`` checks this for every class).

Shape twins
-----------
:data:`SHAPE_TWINS` lists class pairs whose *geometry* has one distribution: the same size
distribution (an equal mixture of the two classes' ``MEAN_SIZES`` distributions), the same part
builder and the same placement prior (:data:`WALL_PROBABILITY`). Only their materials differ
(:mod:`mtc.data.synth.appearance`), so a detector that sees geometry alone cannot tell them
apart and colour/texture -- the image -- is what separates them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..classes import CLASS_NAMES, CLASS_TO_INDEX, MEAN_SIZES

# Non-evaluated objects: the reader must skip their label lines, and they clutter the scenes.
DISTRACTOR_NAMES: tuple[str, ...] = ("lamp", "box", "ottoman")

SHAPE_TWINS: tuple[tuple[str, str], ...] = (("table", "desk"), ("dresser", "night_stand"))
_TWIN_OF = {a: b for a, b in SHAPE_TWINS} | {b: a for a, b in SHAPE_TWINS}

# Full sizes are the class mean times an independent U[1 - s, 1 + s] factor per axis.
SIZE_JITTER = 0.2

# (low, high) full sizes (dx, dy, dz) of the distractors, drawn uniformly per axis.
_DISTRACTOR_SIZE_RANGES = {
    "lamp": ((0.30, 0.30, 1.20), (0.45, 0.45, 1.70)),
    "box": ((0.25, 0.25, 0.20), (0.60, 0.60, 0.55)),
    "ottoman": ((0.40, 0.40, 0.35), (0.70, 0.80, 0.45)),
}

# Chance of being placed with the back against a wall (else free-standing). Twins share theirs.
WALL_PROBABILITY = {
    "bed": 0.8, "table": 0.35, "desk": 0.35, "sofa": 0.7, "chair": 0.0, "toilet": 0.9,
    "dresser": 0.7, "night_stand": 0.7, "bookshelf": 0.9, "bathtub": 0.8,
    "lamp": 0.3, "box": 0.3, "ottoman": 0.1,
}


@dataclass(frozen=True)
class Part:
    """One part: bounds in the object's box frame and the material slot that colours it.

    ``low``/``high`` are the (x, y, z) bounds in metres; ``slot`` names the object's material
    (``"main"``, ``"second"``, ``"third"`` or ``"books"``).
    """

    low: tuple[float, float, float]
    high: tuple[float, float, float]
    slot: str = "main"


def _part(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, slot: str = "main") -> Part:
    return Part((x0, y0, z0), (x1, y1, z1), slot)


def sample_size(classname: str, rng: np.random.Generator) -> np.ndarray:
    """Full sizes (dx, dy, dz) of one object of ``classname`` (a class or a distractor name).

    A shape twin draws from the equal mixture of its pair's two distributions, with the *same*
    random draws whichever twin it is, so twins share their size distribution exactly.
    """
    if classname in _DISTRACTOR_SIZE_RANGES:
        low, high = _DISTRACTOR_SIZE_RANGES[classname]
        return rng.uniform(low, high)
    if classname not in CLASS_TO_INDEX:
        raise ValueError(f"unknown object class {classname!r}; expected one of "
                         f"{CLASS_NAMES + DISTRACTOR_NAMES}")
    if classname in _TWIN_OF:
        pair = sorted((classname, _TWIN_OF[classname]))  # order-independent component choice
        component = pair[int(rng.integers(2))]
    else:
        component = classname
    mean = MEAN_SIZES[CLASS_TO_INDEX[component]]
    return mean * rng.uniform(1 - SIZE_JITTER, 1 + SIZE_JITTER, size=3)


# -- part builders -----------------------------------------------------------------------------
# Each takes the full size (dx, dy, dz) and an rng and returns parts whose union is exactly the
# box [-dx/2, dx/2] x [-dy/2, dy/2] x [-dz/2, dz/2]. "Back" is -x, "front" is +x.

def _bed(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    dz = size[2]
    head = rng.uniform(0.05, 0.10)
    base_top = -c + rng.uniform(0.18, 0.28) * dz
    mattress_top = -c + rng.uniform(0.45, 0.60) * dz
    parts = [
        _part(-a, -a + head, -b, b, -c, c, "third"),                       # headboard
        _part(-a + head, a, -b, b, -c, base_top, "main"),                  # base
        _part(-a + head, a - 0.02, -b + 0.02, b - 0.02, base_top, mattress_top, "second"),
    ]
    pillow_count = 1 if size[1] < 1.3 else 2
    pillow_width = (size[1] - 0.1) / pillow_count - 0.05
    pillow_top = min(mattress_top + rng.uniform(0.08, 0.14), c - 0.02)
    for k in range(pillow_count):
        y0 = -b + 0.05 + k * (pillow_width + 0.05)
        parts.append(_part(-a + head + 0.03, -a + head + 0.03 + rng.uniform(0.3, 0.45),
                           y0, y0 + pillow_width, mattress_top, pillow_top, "second"))
    return parts


def _table(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    """Table and desk (shape twins): a top on four legs, sometimes a lower shelf."""
    a, b, c = size / 2
    top = rng.uniform(0.03, 0.06)
    leg = rng.uniform(0.04, 0.08)
    inset = rng.uniform(0.0, 0.08)
    parts = [_part(-a, a, -b, b, c - top, c, "main")]
    for sx in (-1, 1):
        for sy in (-1, 1):
            x0 = sx * (a - inset) - (leg if sx > 0 else 0)
            y0 = sy * (b - inset) - (leg if sy > 0 else 0)
            parts.append(_part(x0, x0 + leg, y0, y0 + leg, -c, c - top, "second"))
    if rng.random() < 0.3:
        shelf_z = -c + rng.uniform(0.1, 0.25)
        parts.append(_part(-a + inset, a - inset, -b + inset, b - inset, shelf_z, shelf_z + 0.02, "main"))
    return parts


def _sofa(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    dx, dz = size[0], size[2]
    back = rng.uniform(0.15, 0.25) * dx
    arm = min(rng.uniform(0.10, 0.20), 0.2 * size[1])
    seat_top = -c + rng.uniform(0.45, 0.55) * dz
    arm_top = -c + rng.uniform(0.62, 0.78) * dz
    cushion = min(0.12, 0.5 * (seat_top + c))
    parts = [
        _part(-a, -a + back, -b, b, -c, c, "main"),                               # back
        _part(-a, a, -b, -b + arm, -c, arm_top, "main"),                          # arms
        _part(-a, a, b - arm, b, -c, arm_top, "main"),
        _part(-a + back, a, -b + arm, b - arm, -c, seat_top - cushion, "main"),   # base
    ]
    count = 2 if size[1] < 1.7 else 3
    gap = 0.01
    width = (size[1] - 2 * arm - (count - 1) * gap) / count
    for k in range(count):
        y0 = -b + arm + k * (width + gap)
        parts.append(_part(-a + back, a - 0.02, y0, y0 + width, seat_top - cushion, seat_top, "second"))
    return parts


def _chair(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    dz = size[2]
    seat_top = -c + rng.uniform(0.50, 0.58) * dz
    seat = rng.uniform(0.04, 0.07)
    back = rng.uniform(0.04, 0.07)
    leg = rng.uniform(0.03, 0.05)
    parts = [
        _part(-a, a, -b, b, seat_top - seat, seat_top, "second"),                 # seat
        _part(-a, -a + back, -b, b, seat_top, c, "main"),                         # back
    ]
    for x0 in (-a, a - leg):
        for y0 in (-b, b - leg):
            parts.append(_part(x0, x0 + leg, y0, y0 + leg, -c, seat_top - seat, "main"))
    return parts


def _toilet(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    dx, dz = size[0], size[2]
    tank = rng.uniform(0.25, 0.32) * dx
    bowl_top = -c + rng.uniform(0.50, 0.60) * dz
    pedestal_top = -c + 0.6 * (bowl_top + c)
    lid = 0.03
    return [
        _part(-a, -a + tank, -b, b, bowl_top - 0.1, c, "main"),                              # tank
        _part(-a + 0.5 * tank, a - 0.3 * dx, -0.5 * b, 0.5 * b, -c, pedestal_top, "main"),   # pedestal
        _part(-a + 0.6 * tank, a, -0.85 * b, 0.85 * b, pedestal_top, bowl_top - lid, "main"),  # bowl
        _part(-a + tank, a, -0.85 * b, 0.85 * b, bowl_top - lid, bowl_top, "second"),       # seat lid
    ]


def _dresser(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    """Dresser and night stand (shape twins): a carcass with drawer fronts and handles.

    The drawer grid follows from the size alone (one row per ~0.28 m, two columns when wider
    than 0.8 m), so twins of equal size get equal drawers.
    """
    a, b, c = size / 2
    handle, front = 0.02, 0.02
    plinth = rng.uniform(0.04, 0.10)
    body_front = a - handle - front
    parts = [
        _part(-a, body_front, -b, b, -c + plinth, c, "main"),                                     # carcass
        _part(-a, body_front - 0.03, -b + 0.03, b - 0.03, -c, -c + plinth, "third"),              # plinth
    ]
    rows = max(1, round((size[2] - plinth) / 0.28))
    cols = 2 if size[1] > 0.8 else 1
    gap, margin = 0.015, 0.025
    row_height = (size[2] - plinth - 2 * margin - (rows - 1) * gap) / rows
    col_width = (size[1] - 2 * margin - (cols - 1) * gap) / cols
    for row in range(rows):
        z0 = -c + plinth + margin + row * (row_height + gap)
        for col in range(cols):
            y0 = -b + margin + col * (col_width + gap)
            parts.append(_part(body_front, body_front + front, y0, y0 + col_width, z0, z0 + row_height, "second"))
            handle_y = y0 + 0.5 * col_width
            handle_z = z0 + 0.5 * row_height
            parts.append(_part(a - handle, a, handle_y - 0.05, handle_y + 0.05,
                               handle_z - 0.012, handle_z + 0.012, "third"))
    return parts


def _bookshelf(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    """Side panels, top, plinth and shelves; the back is open half the time (the wall shows through)."""
    a, b, c = size / 2
    side = rng.uniform(0.02, 0.035)
    board = rng.uniform(0.02, 0.03)
    plinth = rng.uniform(0.05, 0.09)
    parts = [
        _part(-a, a, -b, -b + side, -c, c), _part(-a, a, b - side, b, -c, c),      # sides
        _part(-a, a, -b + side, b - side, c - board, c),                             # top
        _part(-a, a - 0.01, -b + side, b - side, -c, -c + plinth),                   # plinth
    ]
    back = 0.0
    if rng.random() < 0.5:
        back = 0.01
        parts.append(_part(-a, -a + back, -b + side, b - side, -c + plinth, c - board, "second"))
    levels = max(2, round(size[2] / 0.35))
    spacing = (size[2] - plinth - board) / levels
    shelf_tops = [-c + plinth + k * spacing for k in range(levels)]  # the plinth top is shelf 0
    for z in shelf_tops[1:]:
        parts.append(_part(-a + back, a - 0.01, -b + side, b - side, z - board, z))
    inner = size[1] - 2 * side
    for z in shelf_tops:
        if rng.random() < 0.3:
            continue
        clear = spacing - board
        width = rng.uniform(0.25, 0.8) * inner
        y0 = -b + side + rng.uniform(0, inner - width)
        depth = rng.uniform(0.6, 0.9) * (size[0] - back - 0.01)
        parts.append(_part(-a + back, -a + back + depth, y0, y0 + width,
                           z, z + rng.uniform(0.55, 0.9) * clear, "books"))
    return parts


def _bathtub(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    wall = rng.uniform(0.06, 0.10)
    bottom = rng.uniform(0.08, 0.14)
    return [
        _part(-a, -a + wall, -b, b, -c, c), _part(a - wall, a, -b, b, -c, c),                       # long walls
        _part(-a + wall, a - wall, -b, -b + wall, -c, c), _part(-a + wall, a - wall, b - wall, b, -c, c),
        _part(-a + wall, a - wall, -b + wall, b - wall, -c, -c + bottom, "second"),                 # basin floor
    ]


def _lamp(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    shade = rng.uniform(0.22, 0.32)
    pole = 0.015
    foot = 0.6
    return [
        _part(-foot * a, foot * a, -foot * b, foot * b, -c, -c + 0.03, "third"),   # foot
        _part(-pole, pole, -pole, pole, -c + 0.03, c - shade, "third"),            # pole
        _part(-a, a, -b, b, c - shade, c, "main"),                                 # shade
    ]


def _box(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    lid = min(0.02, 0.1 * size[2])
    return [_part(-a + 0.005, a - 0.005, -b + 0.005, b - 0.005, -c, c - lid), _part(-a, a, -b, b, c - lid, c, "second")]


def _ottoman(size: np.ndarray, rng: np.random.Generator) -> list[Part]:
    a, b, c = size / 2
    leg, leg_height = 0.04, rng.uniform(0.05, 0.10)
    parts = [_part(-a, a, -b, b, -c + leg_height, c)]
    for x0 in (-a + 0.03, a - 0.03 - leg):
        for y0 in (-b + 0.03, b - 0.03 - leg):
            parts.append(_part(x0, x0 + leg, y0, y0 + leg, -c, -c + leg_height, "second"))
    return parts


PART_BUILDERS: dict[str, Callable[[np.ndarray, np.random.Generator], list[Part]]] = {
    "bed": _bed, "table": _table, "desk": _table, "sofa": _sofa, "chair": _chair, "toilet": _toilet,
    "dresser": _dresser, "night_stand": _dresser, "bookshelf": _bookshelf, "bathtub": _bathtub,
    "lamp": _lamp, "box": _box, "ottoman": _ottoman,
}


def build_parts(classname: str, size: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """Parts of one object: ``(bounds, slots)``.

    ``bounds`` is (P, 6) ``[x0, y0, z0, x1, y1, z1]`` in the object's box frame (metres), ``slots``
    the P material slot names.
    """
    try:
        builder = PART_BUILDERS[classname]
    except KeyError:
        raise ValueError(f"unknown object class {classname!r}; expected one of {sorted(PART_BUILDERS)}") from None
    size = np.asarray(size, dtype=np.float64)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
        raise ValueError(f"object size must be 3 positive finite numbers (dx, dy, dz), got {size}")
    parts = builder(size, rng)
    bounds = np.array([p.low + p.high for p in parts], dtype=np.float64)
    return bounds, [p.slot for p in parts]


def footprint_area(size: np.ndarray) -> float:
    return float(size[0] * size[1])


"""Drawing primitives shared by ``mtc-data preview`` and the qualitative figures.

Images are RGB uint8 (H, W, 3). Segmentation maps use the labels of :mod:`mtc.data.classes`
(0 background in black, 255 ignore in white, as the paper's supplement figure shows them).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..data.classes import NUM_SEG_CLASSES, SEG_CLASS_NAMES, SEG_IGNORE
from ..io import atomic_write_bytes
from ..geometry import BOX_EDGES, box_corners, depth_to_camera

# Background black; the classes in well-separated colours (tab10); ignore white.
SEG_PALETTE = np.array([
    [0, 0, 0],
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207], [127, 127, 127],
], dtype=np.uint8)
IGNORE_COLOUR = np.array([255, 255, 255], dtype=np.uint8)
# Camera-space depth (metres) at which box edges are cut when they pass behind the camera.
NEAR_PLANE = 0.05


def colorize_segmentation(labels: np.ndarray) -> np.ndarray:
    """(H, W) integer labels -> (H, W, 3) uint8 colours."""
    labels = np.asarray(labels)
    out = np.empty(labels.shape + (3,), dtype=np.uint8)
    known = labels < NUM_SEG_CLASSES
    out[known] = SEG_PALETTE[labels[known].astype(np.int64)]
    out[~known] = IGNORE_COLOUR
    return out


def class_colour(label: int) -> tuple[int, int, int]:
    """Colour of detection class ``label`` (0..9), the same as its segmentation colour."""
    return tuple(int(c) for c in SEG_PALETTE[label + 1])


def _clip_to_near_plane(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Cut the camera-space segment a-b where it passes behind the near plane; None if all behind."""
    if a[2] < NEAR_PLANE and b[2] < NEAR_PLANE:
        return None
    if a[2] < NEAR_PLANE or b[2] < NEAR_PLANE:
        t = (NEAR_PLANE - a[2]) / (b[2] - a[2])
        cut = a + t * (b - a)
        return (cut, b) if a[2] < NEAR_PLANE else (a, cut)
    return a, b


def _clip_to_rectangle(p: np.ndarray, q: np.ndarray, low: np.ndarray, high: np.ndarray):
    """The part of the pixel segment p-q inside [low, high] (Liang-Barsky); None when none is. The
    ends then fit cv2.line's fixed-point integers, however far off the image a box projects."""
    start, end = 0.0, 1.0
    delta = q - p
    for axis in range(2):
        for step, room in ((-delta[axis], p[axis] - low[axis]), (delta[axis], high[axis] - p[axis])):
            if step == 0:
                if room < 0:
                    return None
                continue
            t = room / step
            if step < 0:
                start = max(start, t)
            else:
                end = min(end, t)
    return None if start > end else (p + start * delta, p + end * delta)


def draw_boxes_3d(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray, Rtilt: np.ndarray, K: np.ndarray,
                  thickness: int = 2, scores: np.ndarray | None = None) -> np.ndarray:
    """Project (M, 7) boxes as wireframes onto a copy of ``image``; the heading face is marked with an X."""
    out = np.ascontiguousarray(image.copy())
    if len(boxes) == 0:
        return out
    boxes, labels = np.asarray(boxes, dtype=np.float64), np.asarray(labels)
    if boxes.ndim != 2 or boxes.shape[1] != 7 or len(labels) != len(boxes):
        raise ValueError(f"draw_boxes_3d: boxes must be (M, 7) with M labels, got {boxes.shape} and {len(labels)} labels")
    if not np.isfinite(boxes).all():
        raise ValueError(f"draw_boxes_3d: box {int(np.flatnonzero(~np.isfinite(boxes).all(1))[0])} is not finite")
    height, width = out.shape[:2]
    margin = 2.0 * max(height, width) + thickness   # lines end well off the image, never overflow
    low, high = np.array([-margin, -margin]), np.array([width + margin, height + margin])
    corners = box_corners(boxes)  # (M, 8, 3)
    camera = depth_to_camera(corners.reshape(-1, 3), np.asarray(Rtilt, dtype=np.float64)).reshape(-1, 8, 3)
    K = np.asarray(K, dtype=np.float64)
    # The front face (+x of the box frame) is corners 1, 2, 6, 5: its diagonals show the heading.
    edges = list(BOX_EDGES) + [(1, 6), (2, 5)]
    for index, (box_camera, label) in enumerate(zip(camera, labels)):
        colour = class_colour(int(label))
        for i, j in edges:
            segment = _clip_to_near_plane(box_camera[i], box_camera[j])
            if segment is None:
                continue
            ends = []
            for point in segment:
                h = K @ point
                ends.append((h[:2] / h[2]) - 1.0)  # K gives MATLAB 1-based pixels
            visible = _clip_to_rectangle(ends[0], ends[1], low, high)
            if visible is None:
                continue
            p, q = (np.round(e * 16).astype(np.int64) for e in visible)  # 4 bits of sub-pixel precision
            cv2.line(out, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, thickness, cv2.LINE_AA, 4)
        if scores is not None:
            top = box_camera[box_camera[:, 2] >= NEAR_PLANE]
            if len(top):
                h = (K @ top.T).T
                uv = h[:, :2] / h[:, 2:3] - 1.0
                anchor = np.clip(uv[np.argmin(uv[:, 1])], low, high)
                cv2.putText(out, f"{scores[index]:.2f}", (int(anchor[0]), int(anchor[1]) - 3),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return out


LEGEND_FIRST_ROW, LEGEND_ROW_PITCH = 14, 20   # baseline of the first entry, and between entries (px)


def _legend_rows(height: int) -> int:
    return max(1, (height - 4 - LEGEND_FIRST_ROW) // LEGEND_ROW_PITCH + 1)


def legend_slot(entry: int, height: int, column_width: int) -> tuple[int, int]:
    """(left x, baseline y) of legend entry ``entry`` in a legend ``height`` pixels tall: the entries
    run down a column and wrap into the next one, so that none is cut off on short images."""
    column, row = divmod(entry, _legend_rows(height))
    return column * column_width, LEGEND_FIRST_ROW + row * LEGEND_ROW_PITCH


def draw_legend(height: int, labels: list[int] | None = None, width: int = 150,
                ignore_colour=IGNORE_COLOUR) -> np.ndarray:
    """A white panel naming the colours of the segmentation labels (all, or the given ones) and the
    ignore swatch (``ignore_colour``) after them, in columns of ``width`` pixels: as many as the
    height needs."""
    entries = list(range(NUM_SEG_CLASSES)) if labels is None else list(labels)
    columns = -(-(len(entries) + 1) // _legend_rows(height))
    panel = np.full((height, width * columns, 3), 255, dtype=np.uint8)
    for index, label in enumerate([*entries, None]):
        x, y = legend_slot(index, height, width)
        colour = tuple(int(c) for c in (ignore_colour if label is None else SEG_PALETTE[label]))
        cv2.rectangle(panel, (x + 6, y - 10), (x + 20, y + 2), colour, -1)
        cv2.rectangle(panel, (x + 6, y - 10), (x + 20, y + 2), (0, 0, 0), 1)
        name = "ignore" if label is None else SEG_CLASS_NAMES[label]
        cv2.putText(panel, name, (x + 26, y), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return panel


TITLE_BAR_HEIGHT = 24
_TITLE_SCALE, _MIN_ONE_LINE_SCALE, _TWO_LINE_SCALE = 0.55, 0.45, 0.38


def _title_lines(title: str, width: int) -> list[tuple[str, float, int]]:
    """(text, font scale, baseline y) per line, so that ``title`` fits ``width`` pixels (6 px margins)
    in the fixed-height bar: one line, smaller if need be, or two (split before " (") on small panels."""
    def fitted(text: str, scale: float) -> float:
        text_width = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0]
        return min(scale, scale * max(width - 12, 1) / max(text_width, 1))

    one_line = fitted(title, _TITLE_SCALE)
    if one_line >= _MIN_ONE_LINE_SCALE or " (" not in title:
        return [(title, max(one_line, 0.3), 17)]
    head, tail = title.split(" (", 1)
    scale = max(min(fitted(head, _TWO_LINE_SCALE), fitted("(" + tail, _TWO_LINE_SCALE)), 0.3)
    return [(head, scale, 10), ("(" + tail, scale, 21)]


def hstack_panels(panels: list[np.ndarray], titles: list[str] | None = None, gap: int = 4) -> np.ndarray:
    """Panels side by side (resized to a common height) with an optional title bar above each."""
    height = max(p.shape[0] for p in panels)
    resized = []
    for panel in panels:
        if panel.shape[0] != height:
            scale = height / panel.shape[0]
            panel = cv2.resize(panel, (max(1, round(panel.shape[1] * scale)), height), interpolation=cv2.INTER_NEAREST)
        resized.append(panel)
    if titles is not None:
        # A title too wide for its panel (small images) is split before " (" and/or drawn smaller.
        titled = []
        for panel, title in zip(resized, titles):
            bar = np.full((TITLE_BAR_HEIGHT, panel.shape[1], 3), 255, dtype=np.uint8)
            for text, scale, baseline in _title_lines(title, panel.shape[1]):
                cv2.putText(bar, text, (6, baseline), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
            titled.append(np.concatenate([bar, panel], 0))
        resized = titled
    spacer = np.full((resized[0].shape[0], gap, 3), 255, dtype=np.uint8)
    row = []
    for index, panel in enumerate(resized):
        if index:
            row.append(spacer)
        row.append(panel)
    return np.concatenate(row, 1)


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB image as PNG atomically (temporary file, then rename)."""
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    return atomic_write_bytes(path, encoded.tobytes())

"""Line charts drawn with OpenCV (no matplotlib in the environment): axes, ticks, a legend, one
polyline per series. Images are RGB uint8, like :mod:`mtc.viz.draw`, and are saved with its
:func:`~mtc.viz.draw.save_png` (atomic)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

__all__ = ["Series", "line_chart", "grid", "SERIES_COLOURS"]

# tab10, RGB: distinct lines for up to 10 series (then they repeat).
SERIES_COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                  (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class Series:
    """One line: ``x`` and ``y`` (same length; NaN points are skipped) and its legend ``label``."""

    label: str
    x: Sequence[float]
    y: Sequence[float]


def _ticks(low: float, high: float, count: int = 5, integer: bool = False) -> np.ndarray:
    """About ``count`` round tick values covering [low, high] (whole numbers only with ``integer``)."""
    step = (high - low) / max(count, 1)
    if integer:
        step = max(step, 1.0)
    magnitude = 10 ** math.floor(math.log10(step)) if step > 0 else 1.0
    step = min((m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= step), default=magnitude)
    # Whole multiples of the step, so the tick at zero is 0 and not a float residue (5.6e-17).
    return np.arange(math.ceil(low / step), math.floor(high / step + 1e-6) + 1) * step + 0.0


def _tick_labels(ticks: np.ndarray) -> list[str]:
    """The linear axis's tick labels at 3 significant digits, or as many more as keep them apart: on
    a narrow axis (a 0.1458 to 0.1476 mAP) 0.1465 and 0.147 would both read 0.147."""
    for digits in range(3, 10):
        labels = [f"{value:.{digits}g}" for value in ticks]
        if len(set(labels)) == len(labels):
            break
    return labels


def _log_ticks(low: float, high: float) -> np.ndarray:
    """Tick positions on a log axis spanning [low, high], both in log10 units: the decades, with the
    2s and 5s between them when the axis spans less than three decades."""
    decades = np.arange(math.floor(low), math.ceil(high) + 1)
    mantissas = (1.0, 2.0, 5.0) if high - low < 3 else (1.0,)
    ticks = np.log10([m * 10.0 ** d for d in decades for m in mantissas])
    ticks = ticks[(ticks >= low - 1e-9) & (ticks <= high + 1e-9)]
    # An axis inside one decade (a 1.2 to 1.8 curve) still gets ticks: its two ends.
    return ticks if len(ticks) >= 2 else np.array([low, high])


def _text(image, text, origin, scale=0.4, colour=(0, 0, 0)) -> None:
    cv2.putText(image, text, (int(origin[0]), int(origin[1])), FONT, scale, colour, 1, cv2.LINE_AA)


def _limits(values: np.ndarray, fixed: tuple[float, float] | None) -> tuple[float, float]:
    if fixed is not None:
        return fixed
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 0.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    pad = (high - low) * 0.05 or max(abs(high) * 0.05, 1e-3)
    return low - pad, high + pad


def line_chart(series: Sequence[Series], title: str, x_label: str, y_label: str,
               x_range: tuple[float, float] | None = None, y_range: tuple[float, float] | None = None,
               size: tuple[int, int] = (360, 480), integer_x: bool = False, log_y: bool = False) -> np.ndarray:
    """An (H, W, 3) uint8 chart of ``series`` (ranges: fixed, or the data's with a 5 % margin;
    ``integer_x``: x ticks at whole numbers only, e.g. epochs; ``log_y``: a logarithmic y axis, for a
    figure that falls by orders of magnitude, such as a gradient norm; values <= 0 are not drawn)."""
    if log_y and y_range is not None and min(y_range) <= 0:
        raise ValueError(f"line_chart: a log y axis needs a positive y_range, got {y_range}")
    height, width = size
    image = np.full((height, width, 3), 255, np.uint8)
    # The title and the y axis's name take a line each above the plot: on one line a long name ran
    # into the title.
    left, right, top, bottom = 58, 12, 40, 44
    legend_rows = min(len(series), 8)
    bottom += 14 * ((legend_rows + 1) // 2)

    def y_values(values) -> np.ndarray:
        values = np.asarray(values, np.float64)
        return np.log10(np.where(values > 0, values, np.nan)) if log_y else values  # NaN: not drawn

    xs = np.concatenate([np.asarray(s.x, np.float64) for s in series]) if series else np.zeros(0)
    ys = np.concatenate([y_values(s.y) for s in series]) if series else np.zeros(0)
    fixed_y = None if y_range is None else tuple(float(v) for v in y_values(y_range))
    (x0, x1), (y0, y1) = _limits(xs, x_range), _limits(ys, fixed_y)
    plot_w, plot_h = width - left - right, height - top - bottom

    def to_pixel(x, y):
        return (left + (np.asarray(x) - x0) / (x1 - x0) * plot_w, top + (1 - (np.asarray(y) - y0) / (y1 - y0)) * plot_h)

    _text(image, title[:70], (left, 16), 0.45)
    y_ticks = _log_ticks(y0, y1) if log_y else _ticks(y0, y1)
    y_labels = [f"{10 ** value:.6g}" for value in y_ticks] if log_y else _tick_labels(y_ticks)  # 1000, not 1e+03
    for value, label in zip(y_ticks, y_labels):
        _, py = to_pixel(x0, value)
        cv2.line(image, (left, int(py)), (width - right, int(py)), (230, 230, 230), 1)
        _text(image, label, (4, py + 4), 0.35)
    x_ticks = _ticks(x0, x1, integer=integer_x)
    for value, label in zip(x_ticks, _tick_labels(x_ticks)):
        px, _ = to_pixel(value, y0)
        cv2.line(image, (int(px), top), (int(px), top + plot_h), (230, 230, 230), 1)
        _text(image, label, (px - 10, top + plot_h + 14), 0.35)
    cv2.rectangle(image, (left, top), (left + plot_w, top + plot_h), (0, 0, 0), 1)
    _text(image, x_label, (left + plot_w // 2 - 4 * len(x_label), top + plot_h + 30), 0.4)
    _text(image, (y_label + " (log scale)" if log_y else y_label)[:40], (4, top - 8), 0.35)
    for index, line in enumerate(series):
        colour = SERIES_COLOURS[index % len(SERIES_COLOURS)]
        x, y = np.asarray(line.x, np.float64), y_values(line.y)
        keep = np.isfinite(x) & np.isfinite(y)
        px, py = to_pixel(x[keep], y[keep])
        points = np.stack([px, py], 1).round().astype(np.int32)
        if len(points) == 1:
            cv2.circle(image, tuple(points[0]), 3, colour, -1, cv2.LINE_AA)
        elif len(points) > 1:
            cv2.polylines(image, [points], False, colour, 2, cv2.LINE_AA)
        if index < legend_rows:
            lx = left + (index % 2) * (plot_w // 2)
            ly = top + plot_h + 44 + 14 * (index // 2)
            cv2.line(image, (lx, ly - 4), (lx + 16, ly - 4), colour, 2)
            _text(image, line.label[:32], (lx + 20, ly), 0.35)
    return image


def grid(panels: Sequence[np.ndarray], columns: int) -> np.ndarray:
    """Equal-size panels in rows of ``columns`` (the last row padded with white)."""
    if not panels:
        raise ValueError("grid needs at least one panel")
    height, width = panels[0].shape[:2]
    blank = np.full_like(panels[0], 255)
    rows = [list(panels[i:i + columns]) for i in range(0, len(panels), columns)]
    rows[-1] += [blank] * (columns - len(rows[-1]))
    return np.concatenate([np.concatenate(row, 1) for row in rows], 0)

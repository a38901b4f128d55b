"""Line plots drawn with OpenCV: the evaluation's error CDF and recall vs DDIM steps vs latency.

The project draws its pictures with OpenCV (:mod:`cf2loc_jax.evaluation.viz`); these two figures are plain
line plots (axes, ticks, grid, legend, a second y axis), which a few OpenCV primitives draw
without adding a plotting library to the dependencies. Everything here is RGB uint8 on white;
text uses OpenCV's Hershey font, which has no degree sign (labels say ``deg``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import cv2
import numpy as np

# Okabe-Ito colours (distinguishable with colour-vision deficiencies), RGB.
PALETTE = ((0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (230, 159, 0), (86, 180, 233),
           (240, 228, 66))
BLACK = (0, 0, 0)
GRID = (225, 225, 225)
THRESHOLD_LINE = (170, 170, 170)
LATENCY = (90, 90, 90)
WHITE = 255

FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_SCALE = 0.45
TITLE_SCALE = 0.55
TEXT_THICKNESS = 1
LINE_THICKNESS = 2
MARKER_RADIUS = 4
TICK_PX = 5
PAD_PX = 6  # between a tick and its label, a label and the axis title
SUBPIXEL_BITS = 4  # cv2's fixed-point ``shift``: coordinates in 1/16 px (smooth anti-aliased lines)
DASH_PX = (9.0, 6.0)  # dash, gap
LEGEND_SAMPLE_PX = 28  # the line sample in front of a legend label
LEGEND_ROW_PX = 20
TARGET_TICKS = 6

# Figure layouts (width x height in pixels) and their margins.
CDF_PANEL_SIZE = (600, 430)  # one panel of the error CDF; the figure is two side by side
CDF_LEGEND_ROW_H = 22
SWEEP_SIZE = (980, 520)
SWEEP_LEGEND_W = 270
MARGIN_LEFT, MARGIN_RIGHT, MARGIN_TOP, MARGIN_BOTTOM = 70, 20, 40, 55
MARGIN_RIGHT_AXIS = 70  # room for a second y axis

MIN_RECALL_AXIS = 10.0  # the recall axis of the sweep reaches at least this (%), so that zeros sit at the bottom
MIN_LATENCY_AXIS_MS = 1.0
AXIS_HEADROOM = 1.05  # the highest point stays below the top of its axis
PERCENT = 100.0
CDF_MAX_XY_M = 3.0
CDF_MAX_THETA_DEG = 180.0
THETA_TICK_DEG = 30.0


@dataclasses.dataclass(frozen=True)
class Axes:
    """A plot rectangle (pixels, ``left, top, width, height``) showing ``x_lim x y_lim``."""

    left: int
    top: int
    width: int
    height: int
    x_lim: tuple[float, float]
    y_lim: tuple[float, float]

    def to_px(self, x, y) -> np.ndarray:
        """Data coordinates -> float pixel coordinates ``[N, 2]`` (y grows downwards)."""
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        (x0, x1), (y0, y1) = self.x_lim, self.y_lim
        px = self.left + (x - x0) / (x1 - x0) * self.width
        py = self.top + self.height - (y - y0) / (y1 - y0) * self.height
        return np.stack([px, py], -1).reshape(-1, 2)

    def with_y(self, y_lim: tuple[float, float]) -> "Axes":
        """The same rectangle with another y range (a second y axis)."""
        return dataclasses.replace(self, y_lim=y_lim)


@dataclasses.dataclass(frozen=True)
class Series:
    """One line of a plot: points, colour, dashed or solid, point markers (``o``, ``s`` or none)."""

    label: str
    x: np.ndarray
    y: np.ndarray
    color: tuple[int, int, int]
    dashed: bool = False
    marker: str = ""


def nice_ticks(lo: float, hi: float, target: int = TARGET_TICKS) -> np.ndarray:
    """About ``target`` round tick values (1, 2, 2.5 or 5 times a power of ten) covering ``[lo, hi]``."""
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(target - 1, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw - 1e-12)
    first = math.ceil(lo / step - 1e-9) * step
    return np.round(np.arange(first, hi + step * 1e-6, step), 10)


def nice_limit(value: float, target: int = TARGET_TICKS) -> float:
    """The smallest round number at or above ``value`` that a tick lands on (an axis' upper end)."""
    value = max(float(value), 1e-9)
    ticks = nice_ticks(0.0, value, target)
    return float(ticks[-1]) if ticks[-1] >= value - 1e-9 else float(ticks[-1] + (ticks[1] - ticks[0]))


def tick_label(v: float) -> str:
    return f"{v:g}"


def canvas(width: int, height: int) -> np.ndarray:
    return np.full((height, width, 3), WHITE, np.uint8)


def _fixed(pts: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(pts) * (1 << SUBPIXEL_BITS)).astype(np.int32).reshape(-1, 1, 2)


def text(img: np.ndarray, s: str, x: float, y: float, align: str = "left", valign: str = "baseline",
         scale: float = TEXT_SCALE, color=BLACK) -> None:
    """Put ``s`` at ``(x, y)``: ``align`` left/center/right, ``valign`` baseline/center/top."""
    (w, h), _ = cv2.getTextSize(s, FONT, scale, TEXT_THICKNESS)
    x -= {"left": 0, "center": w / 2, "right": w}[align]
    y += {"baseline": 0, "center": h / 2, "top": h}[valign]
    cv2.putText(img, s, (int(round(x)), int(round(y))), FONT, scale, color, TEXT_THICKNESS, cv2.LINE_AA)


def vertical_text(img: np.ndarray, s: str, cx: float, cy: float, scale: float = TEXT_SCALE) -> None:
    """``s`` rotated 90 degrees counter-clockwise (a y-axis title), centred on ``(cx, cy)``."""
    (w, h), base = cv2.getTextSize(s, FONT, scale, TEXT_THICKNESS)
    patch = np.full((h + base + 2, w + 2, 3), WHITE, np.uint8)
    cv2.putText(patch, s, (1, h + 1), FONT, scale, BLACK, TEXT_THICKNESS, cv2.LINE_AA)
    patch = cv2.rotate(patch, cv2.ROTATE_90_COUNTERCLOCKWISE)
    ph, pw = patch.shape[:2]
    y0, x0 = int(round(cy - ph / 2)), int(round(cx - pw / 2))
    y0, x0 = max(0, y0), max(0, x0)
    region = img[y0:y0 + ph, x0:x0 + pw]
    np.minimum(region, patch[:region.shape[0], :region.shape[1]], out=region)


def polyline(img: np.ndarray, pts: np.ndarray, color, thickness: int = LINE_THICKNESS, dashed: bool = False) -> None:
    """An anti-aliased line through pixel points ``[N, 2]`` (float), solid or dashed."""
    pts = np.asarray(pts, np.float64).reshape(-1, 2)
    if len(pts) < 2:
        return
    if not dashed:
        cv2.polylines(img, [_fixed(pts)], False, color, thickness, cv2.LINE_AA, SUBPIXEL_BITS)
        return
    seg = np.diff(pts, axis=0)
    length = np.hypot(seg[:, 0], seg[:, 1])
    along = np.concatenate([[0.0], np.cumsum(length)])
    dash, gap = DASH_PX
    for start in np.arange(0.0, along[-1], dash + gap):
        ends = np.array([start, min(start + dash, along[-1])])
        inner = along[(along > ends[0]) & (along < ends[1])]
        s = np.concatenate([ends[:1], inner, ends[1:]])
        piece = np.stack([np.interp(s, along, pts[:, 0]), np.interp(s, along, pts[:, 1])], -1)
        cv2.polylines(img, [_fixed(piece)], False, color, thickness, cv2.LINE_AA, SUBPIXEL_BITS)


def marker(img: np.ndarray, x: float, y: float, shape: str, color) -> None:
    """A filled circle (``o``) or square (``s``) at pixel ``(x, y)``."""
    c = (int(round(x)), int(round(y)))
    if shape == "s":
        r = MARKER_RADIUS
        cv2.rectangle(img, (c[0] - r, c[1] - r), (c[0] + r, c[1] + r), color, -1, cv2.LINE_AA)
    elif shape == "o":
        cv2.circle(img, c, MARKER_RADIUS, color, -1, cv2.LINE_AA)


def draw_series(img: np.ndarray, ax: Axes, s: Series) -> None:
    pts = ax.to_px(s.x, s.y)
    polyline(img, pts, s.color, dashed=s.dashed)
    if s.marker:
        for x, y in pts:
            marker(img, x, y, s.marker, s.color)


def draw_axes(img: np.ndarray, ax: Axes, x_ticks: Sequence[float], y_ticks: Sequence[float], x_title: str,
              y_title: str, title: str = "", x_tick_labels: Sequence[str] | None = None) -> None:
    """Grid, frame, ticks with labels, axis titles and the panel title."""
    x_tick_labels = [tick_label(v) for v in x_ticks] if x_tick_labels is None else x_tick_labels
    left, top, right, bottom = ax.left, ax.top, ax.left + ax.width, ax.top + ax.height
    for v in x_ticks:
        (x, _), = ax.to_px(v, ax.y_lim[0])
        cv2.line(img, (int(round(x)), top), (int(round(x)), bottom), GRID, 1)
    for v in y_ticks:
        (_, y), = ax.to_px(ax.x_lim[0], v)
        cv2.line(img, (left, int(round(y))), (right, int(round(y))), GRID, 1)
    cv2.rectangle(img, (left, top), (right, bottom), BLACK, 1)
    for v, label in zip(x_ticks, x_tick_labels):
        (x, _), = ax.to_px(v, ax.y_lim[0])
        cv2.line(img, (int(round(x)), bottom), (int(round(x)), bottom + TICK_PX), BLACK, 1)
        text(img, label, x, bottom + TICK_PX + PAD_PX, "center", "top")
    for v in y_ticks:
        (_, y), = ax.to_px(ax.x_lim[0], v)
        cv2.line(img, (left - TICK_PX, int(round(y))), (left, int(round(y))), BLACK, 1)
        text(img, tick_label(v), left - TICK_PX - PAD_PX, y, "right", "center")
    text(img, x_title, (left + right) / 2, bottom + TICK_PX + 4 * PAD_PX + 10, "center", "top")
    widest = max((cv2.getTextSize(tick_label(v), FONT, TEXT_SCALE, TEXT_THICKNESS)[0][0] for v in y_ticks), default=0)
    vertical_text(img, y_title, left - TICK_PX - 2 * PAD_PX - widest - 8, (top + bottom) / 2)
    if title:
        text(img, title, (left + right) / 2, top - 2 * PAD_PX, "center", "baseline", TITLE_SCALE)


def draw_right_axis(img: np.ndarray, ax: Axes, ticks: Sequence[float], title: str) -> None:
    """Ticks, labels and title of a second y axis on the right edge of ``ax`` (``ax.y_lim`` its range)."""
    right = ax.left + ax.width
    widest = 0
    for v in ticks:
        (_, y), = ax.to_px(ax.x_lim[0], v)
        cv2.line(img, (right, int(round(y))), (right + TICK_PX, int(round(y))), BLACK, 1)
        text(img, tick_label(v), right + TICK_PX + PAD_PX, y, "left", "center")
        widest = max(widest, cv2.getTextSize(tick_label(v), FONT, TEXT_SCALE, TEXT_THICKNESS)[0][0])
    vertical_text(img, title, right + TICK_PX + 2 * PAD_PX + widest + 8, ax.top + ax.height / 2)


def draw_legend(img: np.ndarray, entries: Sequence[Series], x: float, y: float, columns: int = 1,
                column_w: float = 0.0) -> None:
    """Line samples with labels from ``(x, y)`` (top left), row by row in ``columns`` columns."""
    for i, s in enumerate(entries):
        cx = x + (i % columns) * column_w
        cy = y + (i // columns) * LEGEND_ROW_PX + LEGEND_ROW_PX / 2
        pts = np.array([[cx, cy], [cx + LEGEND_SAMPLE_PX, cy]])
        polyline(img, pts, s.color, dashed=s.dashed)
        if s.marker:
            marker(img, cx + LEGEND_SAMPLE_PX / 2, cy, s.marker, s.color)
        text(img, s.label, cx + LEGEND_SAMPLE_PX + PAD_PX, cy, "left", "center")


# --------------------------------------------------------------------------- the error CDF


def empirical_cdf(errors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The staircase of the empirical CDF ``F(t) = #(error <= t) / n``: points ``(x, y)`` from
    ``(0, 0)``, a vertical jump of ``1/n`` at each sorted error, ending at ``(max, 1)``."""
    e = np.sort(np.asarray(errors, np.float64).ravel())
    n = e.size
    if n == 0:
        return np.zeros(1), np.zeros(1)
    y = np.arange(n + 1) / n
    xs = np.concatenate([[min(0.0, e[0])], np.repeat(e, 2)])
    ys = np.concatenate([np.repeat(y[:-1], 2), y[-1:]])
    return xs, ys


def cdf_at(errors: np.ndarray, t: float) -> float:
    """``F(t)``: the fraction of errors at or below ``t`` (the ``<=`` recall at threshold ``t``)."""
    e = np.sort(np.asarray(errors, np.float64).ravel())
    return float(np.searchsorted(e, t, side="right") / max(e.size, 1))


def truncate(x: np.ndarray, y: np.ndarray, x_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The part of a staircase at ``x <= x_max``, continued flat to ``x_max``."""
    keep = x <= x_max
    return np.append(x[keep], x_max), np.append(y[keep], y[keep][-1] if keep.any() else 0.0)


def error_cdf_figure(curves: Sequence[tuple[str, np.ndarray, np.ndarray]],
                     xy_thresholds: Sequence[float] = (), theta_thresholds: Sequence[float] = (),
                     max_xy_m: float = CDF_MAX_XY_M, max_theta_deg: float = CDF_MAX_THETA_DEG) -> np.ndarray:
    """Two panels, position error (m) and heading error (deg), one staircase per
    ``(label, xy_errors, theta_errors)``; the recall thresholds as thin grey verticals; the legend
    in rows below. The image is ``2 * CDF_PANEL_SIZE[0]`` wide."""
    pw, ph = CDF_PANEL_SIZE
    columns = 3
    rows = max(1, math.ceil(len(curves) / columns))
    img = canvas(2 * pw, ph + rows * LEGEND_ROW_PX + CDF_LEGEND_ROW_H)
    series = [Series(label, np.zeros(0), np.zeros(0), PALETTE[i % len(PALETTE)]) for i, (label, _, _) in enumerate(curves)]
    panels = ((max_xy_m, nice_ticks(0.0, max_xy_m), "position error", "m", xy_thresholds, 1),
              (max_theta_deg, np.arange(0.0, max_theta_deg + 1e-9, THETA_TICK_DEG), "heading error", "deg",
               theta_thresholds, 2))
    y_ticks = nice_ticks(0.0, 1.0)
    for col, (x_max, x_ticks, name, unit, thresholds, which) in enumerate(panels):
        ax = Axes(col * pw + MARGIN_LEFT, MARGIN_TOP, pw - MARGIN_LEFT - MARGIN_RIGHT,
                  ph - MARGIN_TOP - MARGIN_BOTTOM, (0.0, x_max), (0.0, 1.0))
        draw_axes(img, ax, x_ticks, y_ticks, f"{name} x ({unit})", "fraction of queries with error <= x",
                  f"CDF of the {name}")
        for t in thresholds:
            polyline(img, ax.to_px([t, t], [0.0, 1.0]), THRESHOLD_LINE, 1, dashed=True)
        for s, curve in zip(series, curves):
            x, y = truncate(*empirical_cdf(curve[which]), x_max)
            polyline(img, ax.to_px(x, y), s.color)
    draw_legend(img, series, MARGIN_LEFT, ph, columns, (2 * pw - 2 * MARGIN_LEFT) / columns)
    return img


# --------------------------------------------------------------------------- recall vs DDIM steps


def axis_top(series: Sequence[Series], minimum: float) -> float:
    """A round upper end for an axis showing ``series`` (at least ``minimum``)."""
    return nice_limit(max([float(np.max(s.y)) for s in series if len(s.y)] + [minimum]) * AXIS_HEADROOM)


def steps_sweep_figure(steps: Sequence[int], recall: Sequence[Series], latency: Sequence[Series]) -> np.ndarray:
    """Recall (%, left axis) and latency (ms, right axis) over DDIM step counts placed evenly
    (categorical: 1, 2, 5, 10, 20 are far from linear); ``Series.x`` are indices into ``steps``.
    The legend is a column on the right; the image is ``SWEEP_SIZE``."""
    w, h = SWEEP_SIZE
    img = canvas(w, h)
    n = len(steps)
    ax = Axes(MARGIN_LEFT, MARGIN_TOP, w - MARGIN_LEFT - MARGIN_RIGHT_AXIS - SWEEP_LEGEND_W,
              h - MARGIN_TOP - MARGIN_BOTTOM, (-0.5, n - 0.5), (0.0, 1.0))
    top = min(PERCENT, axis_top(recall, MIN_RECALL_AXIS))
    rec_ax = ax.with_y((0.0, top))
    lat_top = axis_top(latency, MIN_LATENCY_AXIS_MS)
    lat_ax = ax.with_y((0.0, lat_top))
    draw_axes(img, rec_ax, np.arange(n), nice_ticks(0.0, top), "DDIM steps", "recall (%)",
              "recall and latency vs DDIM steps", [str(s) for s in steps])
    draw_right_axis(img, lat_ax, nice_ticks(0.0, lat_top), "latency per query (ms)")
    for s in latency:
        draw_series(img, lat_ax, s)
    for s in recall:
        draw_series(img, rec_ax, s)
    draw_legend(img, [*recall, *latency], ax.left + ax.width + MARGIN_RIGHT_AXIS + 2 * PAD_PX, ax.top)
    return img

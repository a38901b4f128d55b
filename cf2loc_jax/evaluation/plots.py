"""Line charts through matplotlib: :func:`line_chart` for a few curves with shaded 95 % bands, and
the evaluation's two figures, the error CDF and recall vs DDIM steps vs latency (:mod:`.figures`).

Figures are :class:`matplotlib.figure.Figure` objects rendered by Agg without pyplot, so nothing
needs a display and no global backend or figure registry is touched. A PNG has a fixed size in
pixels, no timestamp or version in its metadata (the same data gives the same bytes) and is
written atomically. The localization pictures draw on the map raster and stay OpenCV (:mod:`.viz`).
matplotlib is imported with the first figure, so that the commands importing this module
(``train``, ``evaluate``) do not pay its half second at start-up.
"""

from __future__ import annotations

import dataclasses
import os
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# Okabe-Ito colours (distinguishable with colour-vision deficiencies).
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442")
LATENCY = "#5A5A5A"
THRESHOLD_LINE = "#AAAAAA"
GRID = "#E1E1E1"

DPI = 100
CHART_SIZE_PX = (900, 560)  # width, height of a line_chart
CDF_SIZE_PX = (1200, 500)
SWEEP_SIZE_PX = (1000, 520)
LINE_WIDTH_PT = 1.75
THIN_WIDTH_PT = 1.0  # the recall thresholds and the grid
MARKER_SIZE_PT = 5.0
BAND_ALPHA = 0.2  # opacity of a series' shaded interval
CDF_LEGEND_COLUMNS = 3

MIN_RECALL_AXIS = 10.0  # the recall axis of the sweep reaches at least this (%), so that zeros sit at the bottom
MIN_LATENCY_AXIS_MS = 1.0
PERCENT = 100.0
CDF_MAX_XY_M = 3.0
CDF_MAX_THETA_DEG = 180.0
THETA_TICK_DEG = 30.0


@dataclasses.dataclass(frozen=True)
class Series:
    """One curve: points ``(x, y)``, optionally the shaded band ``lo..hi`` around it (a 95 % interval),
    a matplotlib format without colour (``"-"``, ``"--"``, ``":"``, ``"o-"``, ``"s--"``) and a colour
    (default: :data:`PALETTE` by the series' position)."""

    label: str
    x: ArrayLike
    y: ArrayLike
    lo: ArrayLike | None = None
    hi: ArrayLike | None = None
    style: str = "-"
    color: str | None = None

    def __post_init__(self):
        if (self.lo is None) != (self.hi is None):
            raise ValueError(f"series {self.label!r}: give both lo and hi of its band, or neither")
        lengths = {len(np.ravel(v)) for v in (self.x, self.y, self.lo, self.hi) if v is not None}
        if len(lengths) > 1:
            raise ValueError(f"series {self.label!r}: x, y (and lo, hi) differ in length ({sorted(lengths)})")


def new_figure(size_px: tuple[int, int]) -> Figure:
    """An empty figure of ``size_px`` (width, height) pixels at :data:`DPI`, laid out so that its
    titles, labels and an ``outside`` legend fit."""
    from matplotlib.figure import Figure

    return Figure(figsize=(size_px[0] / DPI, size_px[1] / DPI), dpi=DPI, layout="constrained")


def plot_series(ax: Axes, series: Sequence[Series]) -> None:
    """Draw each series on ``ax``, its band under its line."""
    for i, s in enumerate(series):
        color = s.color or PALETTE[i % len(PALETTE)]
        if s.lo is not None:
            ax.fill_between(s.x, s.lo, s.hi, color=color, alpha=BAND_ALPHA, linewidth=0)
        ax.plot(s.x, s.y, s.style, color=color, label=s.label, linewidth=LINE_WIDTH_PT, markersize=MARKER_SIZE_PT)


def format_axes(ax: Axes, *, title: str, x_label: str, y_label: str, x_log: bool = False,
                y_limits: tuple[float | None, float | None] | None = None,
                x_ticks: Sequence[float] | None = None) -> None:
    """Titles, grid, a log x axis, y limits (``None`` keeps that end automatic) and x ticks at
    exactly ``x_ticks`` (e.g. the DDIM step counts on a log axis)."""
    ax.set(title=title, xlabel=x_label, ylabel=y_label)
    ax.grid(True, color=GRID, linewidth=THIN_WIDTH_PT)
    ax.set_axisbelow(True)
    if x_log:
        ax.set_xscale("log")
    if x_ticks is not None:
        ax.set_xticks(list(x_ticks), [f"{t:g}" for t in x_ticks])
        ax.set_xticks([], minor=True)
    if y_limits is not None:
        ax.set_ylim(*y_limits)


def save(fig: Figure, path: str | os.PathLike) -> None:
    """Write ``fig`` as a PNG of its fixed size through a temporary file and a rename, without the
    software version in its metadata (the PNG has no timestamp): the same figure, the same bytes."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    try:
        fig.savefig(tmp, format="png", dpi=DPI, metadata={"Software": None})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def line_chart(path: str | os.PathLike, series: Sequence[Series], *, title: str, x_label: str, y_label: str,
               x_log: bool = False, y_limits: tuple[float | None, float | None] | None = None,
               x_ticks: Sequence[float] | None = None, legend_loc: str = "best",
               size_px: tuple[int, int] = CHART_SIZE_PX) -> Figure:
    """Write ``path``: the ``series`` on one pair of axes with a legend of their labels (``legend_loc``
    as matplotlib's ``loc``); returns the figure (its ``axes[0].lines`` hold the curves)."""
    fig = new_figure(size_px)
    ax = fig.subplots()
    plot_series(ax, series)
    format_axes(ax, title=title, x_label=x_label, y_label=y_label, x_log=x_log, y_limits=y_limits, x_ticks=x_ticks)
    if any(s.label for s in series):
        ax.legend(loc=legend_loc)
    save(fig, path)
    return fig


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


def error_cdf_figure(path: str | os.PathLike, curves: Sequence[tuple[str, np.ndarray, np.ndarray]],
                     xy_thresholds: Sequence[float] = (), theta_thresholds: Sequence[float] = (),
                     max_xy_m: float = CDF_MAX_XY_M, max_theta_deg: float = CDF_MAX_THETA_DEG) -> Figure:
    """Write ``path``: two panels, position error (m) and heading error (°), one staircase per
    ``(label, xy_errors, theta_errors)``, the recall thresholds as thin grey dashed verticals and
    the legend in rows below (:data:`CDF_SIZE_PX`); returns the figure."""
    fig = new_figure(CDF_SIZE_PX)
    axes = fig.subplots(1, 2, sharey=True)
    theta_ticks = np.arange(0.0, max_theta_deg + 1e-9, THETA_TICK_DEG)
    panels = ((1, max_xy_m, xy_thresholds, "position error", "m", None),
              (2, max_theta_deg, theta_thresholds, "heading error", "°", theta_ticks))
    for ax, (which, x_max, thresholds, name, unit, ticks) in zip(axes, panels):
        for t in thresholds:
            ax.axvline(t, color=THRESHOLD_LINE, linestyle="--", linewidth=THIN_WIDTH_PT)
        plot_series(ax, [Series(c[0], *truncate(*empirical_cdf(c[which]), x_max)) for c in curves])
        format_axes(ax, title=f"CDF of the {name}", x_label=f"{name} x ({unit})",
                    y_label="fraction of queries with error ≤ x", y_limits=(0.0, 1.0), x_ticks=ticks)
        ax.set_xlim(0.0, x_max)
        ax.label_outer()
    if curves:
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center",
                   ncols=min(len(curves), CDF_LEGEND_COLUMNS))
    save(fig, path)
    return fig


# --------------------------------------------------------------------------- recall vs DDIM steps


def steps_sweep_figure(path: str | os.PathLike, steps: Sequence[int], recall: Sequence[Series],
                       latency: Sequence[Series]) -> Figure:
    """Write ``path``: recall (%, left axis) and latency (ms, right axis) over the DDIM step counts
    on a log axis (1, 2, 5, 10, 20 spread about evenly), the legend in a column on the right
    (:data:`SWEEP_SIZE_PX`); returns the figure."""
    fig = new_figure(SWEEP_SIZE_PX)
    ax = fig.subplots()
    right = ax.twinx()
    plot_series(ax, recall)
    plot_series(right, latency)
    format_axes(ax, title="recall and latency vs DDIM steps", x_label="DDIM steps", y_label="recall (%)",
                x_log=True, x_ticks=steps)
    ax.set_ylim(0.0, min(PERCENT, max(ax.get_ylim()[1], MIN_RECALL_AXIS)))
    right.set_ylim(0.0, max(right.get_ylim()[1], MIN_LATENCY_AXIS_MS))
    right.set_ylabel("latency per query (ms)")
    handles = [h for a in (ax, right) for h in a.get_legend_handles_labels()[0]]
    fig.legend(handles=handles, loc="outside right upper")
    save(fig, path)
    return fig

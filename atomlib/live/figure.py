"""The live view's figure: a :class:`~atomlib.live.model.LiveState` drawn as a PNG.

One matplotlib Figure (object API, Agg canvas, no pyplot: it may be drawn on any one thread) is built once, with
a fixed layout, and updated in place, which keeps a redraw to about 0.1 s:

* the latest scan, forward and backward (nm), with the adatoms found in it (cyan ×), the current target
  (green ○), a build's design sites (white ○) and planned path (white dashes), and the last manipulation's tip
  path (magenta, start ▸ end);
* the last manipulation's current trace (nA against s);
* over the episodes: rolling success, rolling error of the successful ones (nm) and scans per manipulation.
"""

from __future__ import annotations

import io
import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image

from atomlib.live.model import LiveState

__all__ = ["LiveFigure"]


class LiveFigure:
    """Draws :class:`LiveState` snapshots; :meth:`png` returns the PNG bytes of the latest."""

    def __init__(self, width_in: float = 10.0, height_in: float = 6.2, dpi: int = 72) -> None:
        self.fig = Figure(figsize=(width_in, height_in), dpi=dpi)
        FigureCanvasAgg(self.fig)
        # A fixed layout: a layout engine would cost more than the rest of a redraw.
        grid = self.fig.add_gridspec(2, 3, height_ratios=(1.35, 1.0), left=0.07, right=0.985, bottom=0.08, top=0.95,
                                     wspace=0.32, hspace=0.42)
        self.ax_scan = [self.fig.add_subplot(grid[0, i]) for i in (0, 1)]
        self.ax_trace = self.fig.add_subplot(grid[0, 2])
        self.ax_metrics = [self.fig.add_subplot(grid[1, i]) for i in range(3)]
        self.images, self.adatoms, self.targets, self.sites, self.plans, self.tips = [], [], [], [], [], []
        for ax, title in zip(self.ax_scan, ("forward", "backward"), strict=True):
            ax.set(title=title, xlabel="x (nm)", ylabel="y (nm)")
            self.images.append(ax.imshow(np.zeros((2, 2)), origin="lower", cmap="afmhot", extent=(0, 1, 0, 1)))
            self.sites.append(ax.plot([], [], "o", mfc="none", mec="white", ms=7, mew=0.8)[0])
            self.plans.append(ax.plot([], [], "--", color="white", lw=1.2)[0])
            self.tips.append(ax.plot([], [], "-", color="magenta", lw=1.5)[0])
            self.adatoms.append(ax.plot([], [], "x", color="cyan", ms=8, mew=1.5)[0])
            self.targets.append(ax.plot([], [], "o", mfc="none", mec="lime", ms=11, mew=1.5)[0])
        self.ax_trace.set(title="current trace", xlabel="time (s)", ylabel="current (nA)")
        self.trace = self.ax_trace.plot([], [], lw=0.8)[0]
        self.metric_lines = []
        for ax, title, ylabel in zip(self.ax_metrics, ("rolling success", "rolling error (successes)",
                                                       "scans / manipulation, resets too"), ("rate", "error (nm)", "scans"),
                                     strict=True):
            ax.set(title=title, xlabel="episode", ylabel=ylabel)
            self.metric_lines.append(ax.plot([], [], "-", lw=1.2)[0])
        self.ax_metrics[0].set_ylim(-0.02, 1.02)
        self._frame_title = self.ax_scan[0].set_title("forward", loc="center")

    def draw(self, state: LiveState) -> None:
        """Update every artist from ``state``."""
        scan = state.scan
        if scan is not None:
            (x0, y0), size = scan.region.origin_nm, scan.region.size_nm
            extent = (x0, x0 + size, y0, y0 + size)
            for im, raw in zip(self.images, (scan.forward_nm, scan.backward_nm), strict=True):
                data = _flatten(raw)
                im.set_data(data)
                im.set_extent(extent)
                lo, hi = _range(data)
                im.set_clim(lo, hi)
            for ax in self.ax_scan:
                ax.set_xlim(extent[0], extent[1])
                ax.set_ylim(extent[2], extent[3])
        self._frame_title.set_text(f"forward, frame {state.frames}")
        xy = state.adatoms_nm
        path = state.plan_path_nm
        m = state.manipulation
        for k in range(2):
            self.adatoms[k].set_data(xy[:, 0], xy[:, 1])
            t = state.target_nm
            self.targets[k].set_data(*(([t[0]], [t[1]]) if t is not None else ([], [])))
            s = state.sites_nm
            self.sites[k].set_data(*((s[:, 0], s[:, 1]) if s is not None else ([], [])))
            self.plans[k].set_data(*((path[:, 0], path[:, 1]) if path is not None else ([], [])))
            if m is not None and len(m.tip_x_nm):
                self.tips[k].set_data(m.tip_x_nm, m.tip_y_nm)
            elif m is not None:
                self.tips[k].set_data([m.start_nm[0], m.end_nm[0]], [m.start_nm[1], m.end_nm[1]])
        if m is not None and len(m.current_A):
            self.trace.set_data(np.asarray(m.time_s), np.asarray(m.current_A) * 1e9)
            self._autoscale(self.ax_trace)
        episodes = np.arange(state.episodes)
        for line, ax, ys in zip(self.metric_lines, self.ax_metrics,
                                (state.rolling_success, state.rolling_error_nm,
                                 state.rolling_scans_per_manipulation), strict=True):
            line.set_data(episodes, np.asarray(ys, float))
            self._autoscale(ax, keep_y=ax is self.ax_metrics[0])

    def png(self, state: LiveState) -> bytes:
        """Draw ``state`` and return the figure as PNG bytes."""
        self.draw(state)
        self.fig.canvas.draw()
        buf = io.BytesIO()
        # Pillow's fastest compression: a third of matplotlib's print_png time, and the view redraws often.
        Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())).save(buf, format="PNG", compress_level=1)
        return buf.getvalue()

    @staticmethod
    def _autoscale(ax, keep_y: bool = False) -> None:
        ax.relim()
        ax.autoscale_view(scaley=not keep_y)


def _range(image: np.ndarray) -> tuple[float, float]:
    """Colour limits of a scan: its finite minimum and maximum (a flat image gets a small span)."""
    finite = np.asarray(image, float)[np.isfinite(image)]
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    if not math.isfinite(hi - lo) or hi - lo < 1e-12:
        return lo - 0.5, lo + 0.5
    return lo, hi


def _flatten(image: np.ndarray) -> np.ndarray:
    """The image less its least-squares plane (a tilted sample would hide the adatoms' contrast)."""
    z = np.asarray(image, float)
    ok = np.isfinite(z)
    if ok.sum() < 3:
        return z
    rows, cols = np.indices(z.shape)
    a = np.column_stack([rows[ok], cols[ok], np.ones(ok.sum())])
    coef, *_ = np.linalg.lstsq(a, z[ok], rcond=None)
    return z - (coef[0] * rows + coef[1] * cols + coef[2])

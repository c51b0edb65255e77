"""Plotting primitives shared by the diagnostics, the study and ``geosem eval --viz``.

Everything draws on a matplotlib ``Axes`` given by the caller (the Agg backend: no display is
needed), in the conventions of :mod:`geosem.geometry`:

- a satellite tile is drawn in **satellite-frame metres** (``x`` east to the right, ``y`` north
  up; ``imshow`` extent ``[-W/2, W/2] x [-H/2, H/2]`` times ``mpp`` with row 0 at the top), so
  poses, cell centres and heatmaps are plotted with their metric ``(east, north)`` directly;
- a pose marker sits at the camera position ``t`` of ``T_sat_from_grd``; its heading arrow points
  along the ground frame's forward axis ``R(yaw) @ (0, 1) = (sin yaw, cos yaw)`` (compass yaw:
  0 north, 90 east);
- a heatmap over the tile is an ``[n, n]`` array on the tile's cell grid (row 0 north), the
  layout of ``SatelliteCanvas.cell_centres_m(n)``.

Images are ``[3, H, W]`` float tensors / arrays in [0, 1] (the sample contract) or ``[H, W, 3]``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

# pose-marker colours used throughout (ground truth vs prediction)
GT_COLOUR = "#00d000"
PRED_COLOUR = "#ff2020"


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (import it through here, never at module level)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] = (4.0, 4.0)):
    """``(fig, axes [nrows, ncols])``: a figure of ``ncols x nrows`` panels of ``size`` inches each."""
    plt = pyplot()
    fig, axes = plt.subplots(nrows, ncols, figsize=(size[0] * ncols, size[1] * nrows), squeeze=False)
    return fig, axes


def save(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as a PNG (parent folders created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return path


def to_hwc(img) -> np.ndarray:
    """``[3, H, W]`` / ``[H, W, 3]`` / ``[H, W]`` tensor or array -> float ``[H, W, (3)]`` in [0, 1]
    (uint8 images, as the loader gives them, are divided by 255)."""
    scale = 1.0 / 255.0 if str(getattr(img, "dtype", "")) in ("torch.uint8", "uint8") else 1.0
    a = img.detach().float().cpu().numpy() if hasattr(img, "detach") else np.asarray(img, dtype=np.float32)
    a = a * scale if scale != 1.0 else a
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    return np.clip(a, 0.0, 1.0)


def tile_extent_m(height_px: int, width_px: int, mpp: float) -> tuple[float, float, float, float]:
    """``imshow`` extent ``(left, right, bottom, top)`` of a tile in satellite metres."""
    w, h = width_px * float(mpp) / 2.0, height_px * float(mpp) / 2.0
    return (-w, w, -h, h)


def draw_tile(ax, sat, mpp: float, title: str | None = None):
    """Draw a north-up tile in satellite metres; returns its extent."""
    img = to_hwc(sat)
    extent = tile_extent_m(img.shape[0], img.shape[1], mpp)
    ax.imshow(img, extent=extent, origin="upper", interpolation="bilinear")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    if title:
        ax.set_title(title, fontsize=9)
    return extent


def heading_vector(yaw_deg: float) -> np.ndarray:
    """Unit ``(east, north)`` of the forward axis at compass ``yaw_deg``: ``(sin yaw, cos yaw)``."""
    r = np.deg2rad(float(yaw_deg))
    return np.array([np.sin(r), np.cos(r)])


def draw_pose(ax, xy_sat, yaw_deg: float | None, colour: str = GT_COLOUR, label: str | None = None,
              arrow_m: float = 8.0, marker: str = "o") -> None:
    """A position marker at ``xy_sat = (east, north)`` and, unless ``yaw_deg`` is None, an arrow
    of ``arrow_m`` metres along the heading."""
    x, y = float(xy_sat[0]), float(xy_sat[1])
    ax.plot([x], [y], marker=marker, color=colour, markersize=7, markeredgecolor="black", label=label,
            linestyle="none")
    if yaw_deg is not None:
        dx, dy = heading_vector(yaw_deg) * arrow_m
        ax.annotate("", xy=(x + dx, y + dy), xytext=(x, y),
                    arrowprops={"arrowstyle": "->", "color": colour, "lw": 2})


def draw_heatmap(ax, heat, extent: tuple[float, float, float, float], alpha: float = 0.55,
                 cmap: str = "magma", vmin: float | None = None, vmax: float | None = None,
                 mask=None):
    """Overlay an ``[n, n]`` map on the cell grid of a tile drawn with ``extent`` (row 0 north).

    ``mask`` (bool ``[n, n]``, True = shown) hides the cells that are False. Returns the image.
    """
    h = to_array(heat).astype(np.float64)
    if mask is not None:
        h = np.ma.masked_where(~to_array(mask).astype(bool), h)
    return ax.imshow(h, extent=extent, origin="upper", alpha=alpha, cmap=cmap, vmin=vmin, vmax=vmax,
                     interpolation="nearest")


def to_array(x) -> np.ndarray:
    return x.detach().float().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def draw_points(ax, xy, colour: str, label: str | None = None, size: float = 12.0, marker: str = "o",
                values=None, cmap: str = "viridis"):
    """Scatter ``[N, 2]`` metric points; coloured by ``values`` when given."""
    p = to_array(xy).reshape(-1, 2)
    if values is not None:
        return ax.scatter(p[:, 0], p[:, 1], c=to_array(values).reshape(-1), s=size, marker=marker,
                          cmap=cmap, label=label, edgecolors="none")
    edge = None if marker in ("x", "+", "1", "2", "3", "4", "|", "_") else "none"
    return ax.scatter(p[:, 0], p[:, 1], color=colour, s=size, marker=marker, label=label, edgecolors=edge)


def draw_segments(ax, xy_from, xy_to, colour: str = "white", alpha: float = 0.6, lw: float = 0.8) -> None:
    """Line segments between matching rows of two ``[N, 2]`` point sets (target -> prediction)."""
    a, b = to_array(xy_from).reshape(-1, 2), to_array(xy_to).reshape(-1, 2)
    for (x0, y0), (x1, y1) in zip(a, b):
        ax.plot([x0, x1], [y0, y1], color=colour, alpha=alpha, lw=lw)


def panorama_strip(ax, grd, title: str | None = None) -> None:
    """A ground image (panorama or pinhole) without axes ticks."""
    ax.imshow(to_hwc(grd), aspect="auto", interpolation="bilinear")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)


def cumulative_curve(errors) -> tuple[np.ndarray, np.ndarray]:
    """``(sorted errors, percentage of samples with error <= each)`` of a 1-D array."""
    e = np.sort(np.asarray(errors, dtype=np.float64).reshape(-1))
    frac = 100.0 * np.arange(1, e.size + 1) / max(e.size, 1)
    return e, frac


def draw_cumulative(ax, errors: Mapping[str, Sequence[float]], thresholds: Sequence[float] = (),
                    xlabel: str = "error", xmax: float | None = None) -> None:
    """Cumulative error curves, one per named error array, with vertical lines at ``thresholds``."""
    for name, e in errors.items():
        x, y = cumulative_curve(e)
        ax.step(np.concatenate([[0.0], x]), np.concatenate([[0.0], y]), where="post", label=name)
    for t in thresholds:
        ax.axvline(float(t), color="grey", linestyle=":", lw=1)
    if xmax is not None:
        ax.set_xlim(0.0, xmax)
    ax.set_ylim(0.0, 100.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("samples with error <= x (%)")
    ax.grid(alpha=0.3)
    if errors:
        ax.legend(fontsize=8)


def draw_bars(ax, names: Sequence[str], values: Sequence[float], low: Sequence[float] | None = None,
              high: Sequence[float] | None = None, ylabel: str = "", colours: Sequence[str] | None = None,
              zero_line: bool = False) -> None:
    """Bars with asymmetric intervals ``[low, high]`` (absolute bounds, not offsets)."""
    v = np.asarray(values, dtype=np.float64)
    x = np.arange(len(names))
    yerr = None
    if low is not None and high is not None:
        lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        yerr = np.stack([np.maximum(v - lo, 0.0), np.maximum(hi - v, 0.0)])
    ax.bar(x, v, yerr=yerr, capsize=4, color=colours)
    ax.set_xticks(x)
    ax.set_xticklabels(list(names), rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    if zero_line:
        ax.axhline(0.0, color="black", lw=0.8)
    ax.grid(axis="y", alpha=0.3)


# ---- composite figures of `geosem eval --viz` and the validation images in TensorBoard ------------
# solver mode -> colour of its predicted pose (the ground truth is GT_COLOUR)
MODE_COLOURS = {"ransac": PRED_COLOUR, "no_ransac": "#ff9900", "pred": PRED_COLOUR}


def draw_poses(ax, sample: Mapping, arrow_m: float) -> None:
    """Ground truth and every predicted pose of ``sample`` (see :func:`sample_figure`)."""
    draw_pose(ax, sample["gt_xy"], sample["gt_yaw"], GT_COLOUR, "ground truth", arrow_m)
    for mode, (xy, yaw, ok) in sample["pred"].items():
        label = mode.replace("_", " ") + ("" if ok else " (failed)")
        draw_pose(ax, xy, yaw, MODE_COLOURS.get(mode, PRED_COLOUR), label, arrow_m, marker="X")


def sample_figure(sample: Mapping, title: str | None = None):
    """One evaluated sample: the ground image on top; below, the tile with the ground-truth and
    predicted poses (position + heading arrow) and the matching heatmap over the tile.

    ``sample``: ``grd [3, H, W]``, ``sat [3, Hs, Ws]``, ``mpp``, ``gt_xy (east, north)``,
    ``gt_yaw`` (deg), ``pred`` (mode -> ``(xy, yaw_deg, ok)``), ``heat`` (``[n, n]`` matching
    mass of each satellite cell, row 0 north, or None). Returns the figure.
    """
    plt = pyplot()
    fig = plt.figure(figsize=(8.0, 7.0))
    spec = fig.add_gridspec(2, 2, height_ratios=(1.0, 2.0))
    panorama_strip(fig.add_subplot(spec[0, :]), sample["grd"], title or str(sample.get("sample_id", "")))
    ax_tile, ax_heat = fig.add_subplot(spec[1, 0]), fig.add_subplot(spec[1, 1])
    extent = draw_tile(ax_tile, sample["sat"], sample["mpp"], "tile: ground truth and predictions")
    arrow_m = 0.12 * (extent[1] - extent[0])
    draw_poses(ax_tile, sample, arrow_m)
    ax_tile.legend(fontsize=7, loc="lower left")
    draw_tile(ax_heat, sample["sat"], sample["mpp"], "matching mass per satellite cell")
    if sample.get("heat") is not None:
        draw_heatmap(ax_heat, sample["heat"], extent)
    draw_poses(ax_heat, sample, arrow_m)
    fig.tight_layout()
    return fig


def error_curves_figure(errors: Mapping[str, Mapping[str, Sequence[float]]], loc_thresholds: Sequence[float],
                        ori_thresholds: Sequence[float], loc_max: float | None = None):
    """Cumulative localisation (m) and orientation (deg) error curves, one line per name in
    ``errors`` (name -> ``{'loc_m': [...], 'ori_deg': [...]}``), recall thresholds dotted."""
    fig, axes = figure(1, 2, size=(4.5, 3.6))
    draw_cumulative(axes[0, 0], {k: v["loc_m"] for k, v in errors.items()}, loc_thresholds,
                    "localisation error (m)", loc_max)
    draw_cumulative(axes[0, 1], {k: v["ori_deg"] for k, v in errors.items()}, ori_thresholds,
                    "orientation error (deg)", 180.0)
    fig.tight_layout()
    return fig


def figure_array(fig, dpi: int = 100, close: bool = True) -> np.ndarray:
    """The rendered figure as ``[3, H, W]`` float32 in [0, 1] (for TensorBoard's ``add_image``)."""
    fig.set_dpi(dpi)
    fig.canvas.draw()
    rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(np.float32) / 255.0
    if close:
        pyplot().close(fig)
    return np.ascontiguousarray(np.moveaxis(rgb, -1, 0))

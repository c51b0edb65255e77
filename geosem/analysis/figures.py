"""Figures of the diagnostic and of the study, drawn with the primitives of :mod:`geosem.viz`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from geosem import viz
from geosem.geometry import SE2, BEVGrid, SatelliteCanvas


def query_cells(used: torch.Tensor, k: int) -> list[int]:
    """``k`` used ground cells spread over the grid (row-major quantiles of the used cells)."""
    idx = torch.nonzero(used, as_tuple=False).reshape(-1).tolist()
    if not idx:
        return []
    picks = np.linspace(0, len(idx) - 1, num=min(k, len(idx)) + 2)[1:-1].round().astype(int)
    return [idx[p] for p in picks] or idx[:1]


def ground_over_tile(map_grd: torch.Tensor, T_sat_from_grd: SE2, grid: BEVGrid, hw: tuple[int, int],
                     mpp: float) -> tuple[np.ndarray, np.ndarray]:
    """A ground BEV map ``[C, n, n]`` resampled onto the tile pixels under ``T_sat_from_grd``
    (one sample): ``([H, W, C], inside [H, W])``, bilinear between cell centres."""
    h, w = hw
    canvas = SatelliteCanvas(h, w, float(mpp))
    r, c = torch.arange(h) + 0.5, torch.arange(w) + 0.5
    xy_sat = canvas.to_metres(torch.stack(torch.meshgrid(r, c, indexing="ij"), -1))  # [H, W, 2]
    xy_grd = T_sat_from_grd.inverse().apply(xy_sat.reshape(1, -1, 2)).reshape(1, h, w, 2)
    g = grid.to_normalised(xy_grd)
    out = F.grid_sample(map_grd[None].float(), g, align_corners=True, padding_mode="zeros")[0]
    inside = (g.abs() <= 1.0).all(-1)[0]
    return out.permute(1, 2, 0).numpy(), inside.numpy()


def pca_colours(*maps: torch.Tensor) -> list[torch.Tensor]:
    """Shared 3-D PCA colours of ``[D, h, w]`` maps (one basis, so equal colours = equal
    descriptors across maps) -> ``[3, h, w]`` in [0, 1]."""
    from geosem.train.runlog import _pca3

    return _pca3(*[m.detach().float().cpu() for m in maps])


def diagnose_figure(path: Path, sample: dict, ctx, c, i: int, n_queries: int = 4) -> Path:
    """Sample ``i`` of a batch: the ground image; the tile with targets, predicted peaks and the GT
    pose; the ground descriptors over the tile under the GT pose next to the satellite ones (one
    PCA basis, paper Fig. 3); the column mass; the matching heatmaps of ``n_queries`` cells."""
    sat, grd, mpp = sample["sat"], sample["grd"], float(sample["sat_mpp"])
    T = SE2.from_yaw_t(sample["gt_yaw_deg"].reshape(1), sample["gt_xy_m"].reshape(1, 2))
    gt_xy, gt_yaw = sample["gt_xy_m"].tolist(), float(sample["gt_yaw_deg"])
    used, n_sat, grid = c.used[i].cpu(), ctx.n_sat, ctx.grid
    plt = viz.pyplot()
    fig = plt.figure(figsize=(16, 10.5))
    gs = fig.add_gridspec(3, 4, height_ratios=[0.55, 1, 1])
    viz.panorama_strip(fig.add_subplot(gs[0, :]), grd, title=f"{sample['sample_id']}: ground image")
    tgt, prd = c.xy_target[i][used].cpu(), c.xy_pred[i][used].cpu()
    err = c.err_m[i][used].cpu()

    ax = fig.add_subplot(gs[1, 0])
    viz.draw_tile(ax, sat, mpp, title=f"targets (o) -> peaks (x); mean {err.mean():.2f} m")
    step = max(1, len(tgt) // 150)
    viz.draw_segments(ax, tgt[::step], prd[::step])
    viz.draw_points(ax, tgt[::step], "cyan", size=6)
    viz.draw_points(ax, prd[::step], viz.PRED_COLOUR, size=10, marker="x")
    viz.draw_pose(ax, gt_xy, gt_yaw, label="GT pose")

    col_grd, col_sat = pca_colours(sample["desc_grd"], sample["desc_sat"])
    img, inside = ground_over_tile(col_grd, T, grid, tuple(sat.shape[-2:]), mpp)
    ax = fig.add_subplot(gs[1, 1])
    extent = viz.draw_tile(ax, sat * 0.4, mpp, title="ground descriptors under the GT pose")
    ax.imshow(np.concatenate([img, inside[..., None].astype(np.float32)], -1), extent=extent, origin="upper")
    viz.draw_pose(ax, gt_xy, gt_yaw)
    ax = fig.add_subplot(gs[1, 2])
    viz.draw_tile(ax, sat * 0.4, mpp, title="satellite descriptors (same PCA basis)")
    viz.draw_heatmap(ax, col_sat.permute(1, 2, 0), extent, alpha=0.9)
    viz.draw_pose(ax, gt_xy, gt_yaw)
    ax = fig.add_subplot(gs[1, 3])
    viz.draw_tile(ax, sat * 0.4, mpp, title="column mass sum_k w under the GT pose")
    if sample.get("mass") is not None:
        m_img, m_in = ground_over_tile(sample["mass"].reshape(1, *grid.shape), T, grid,
                                       tuple(sat.shape[-2:]), mpp)
        im = viz.draw_heatmap(ax, m_img[..., 0], extent, alpha=0.8, cmap="viridis", vmin=0.0, mask=m_in)
        fig.colorbar(im, ax=ax, fraction=0.046)
    viz.draw_pose(ax, gt_xy, gt_yaw)

    for j, g in enumerate(query_cells(used, n_queries)):
        ax = fig.add_subplot(gs[2, j])
        logits = ctx.logits[i, :, g].detach().cpu().masked_fill(~ctx.valid_sat[i].cpu(), float("-inf"))
        heat = logits.softmax(0).reshape(n_sat, n_sat)
        extent = viz.draw_tile(ax, sat, mpp, title=f"cell {g}: error {float(c.err_m[i, g]):.2f} m")
        viz.draw_heatmap(ax, heat, extent, alpha=0.6)
        viz.draw_points(ax, c.xy_target[i, g].cpu(), "cyan", size=60, label="target")
        viz.draw_points(ax, c.xy_pred[i, g].cpu(), viz.PRED_COLOUR, size=60, marker="x", label="peak")
        viz.draw_pose(ax, gt_xy, gt_yaw, arrow_m=5.0)
        if j == 0:
            ax.legend(fontsize=7, loc="lower left")
    for ax in fig.axes[1:]:  # one metric y label per row of tiles
        if ax.get_subplotspec().colspan.start > 0 and ax.get_ylabel() == "north (m)":
            ax.set_ylabel("")
    return viz.save(fig, path)


def cumulative_figure(path: Path, errors: Mapping[str, Mapping[str, Sequence[float]]]) -> Path:
    """Cumulative localisation / orientation error curves.

    ``errors``: ``{'loc_m': {variant: per-sample errors}, 'ori_deg': {...}}``."""
    fig, axes = viz.figure(1, 2, size=(5.5, 4.2))
    viz.draw_cumulative(axes[0, 0], errors.get("loc_m", {}), thresholds=(1, 3, 5),
                        xlabel="localisation error (m)")
    viz.draw_cumulative(axes[0, 1], errors.get("ori_deg", {}), thresholds=(5, 10, 20),
                        xlabel="orientation error (deg)", xmax=180.0)
    return viz.save(fig, path)


def bars_figure(path: Path, panels: Sequence[tuple[str, Sequence[str], Sequence[float], Sequence[float],
                                                   Sequence[float], bool]]) -> Path:
    """One bar panel per ``(ylabel, names, values, low, high, zero_line)``."""
    fig, axes = viz.figure(1, max(1, len(panels)), size=(4.5, 4.0))
    for ax, (label, names, values, low, high, zero) in zip(axes[0], panels):
        viz.draw_bars(ax, names, values, low, high, zero_line=zero)
        ax.set_title(label, fontsize=9)
    return viz.save(fig, path)

"""Run logging: a text log file, TensorBoard scalars and images (main process only).

Images (every ``train.image_every`` steps, first sample of the batch), when ``pred`` has the
FG^2 keys ``desc_grd`` / ``desc_sat`` ``[B, D, n, n]``:

- ``images/match_heatmap``: the satellite tile with the matching probability of the ground
  cell under the camera (the grid centre) against every satellite cell, in red;
- ``images/bev_over_sat``: left, the satellite descriptors; right, the lifted ground BEV
  descriptors warped onto the tile with the ground-truth pose (same 3-D PCA colours), so an
  aligned model shows matching colours in matching places.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas

LOG = logging.getLogger("geosem.train")


class StderrHandler(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when a record is written (a captured or
    redirected stderr keeps working; tqdm's ``logging_redirect_tqdm`` recognises it)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ assigns it; the property wins
        pass


RANK_LOCAL = {"rank_local": True}  # LOG.warning(..., extra=RANK_LOCAL): an event of this rank alone
DATE_FORMAT = "%Y-%m-%d %H:%M:%S"


class _EventFilter(logging.Filter):
    """On ranks other than 0, stderr gets errors and the warnings marked :data:`RANK_LOCAL` only:
    every rank logs the events they all agree on (a skipped step, a stop), and rank 0 says them once."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR or bool(getattr(record, "rank_local", False))


def log_format(rank: int, host: str | None = None) -> logging.Formatter:
    """``2026-01-02 03:04:05 [rank/host] LEVEL message``."""
    import socket

    host = (host or socket.gethostname()).split(".")[0]
    return logging.Formatter(f"%(asctime)s [{rank}/{host}] %(levelname)s %(message)s", DATE_FORMAT)


def setup_text_log(run_dir: Path | None, is_main: bool, to_file: bool = True,
                   filename: str = "train.log") -> logging.Logger:
    """Every line carries the date and ``[rank/host]``. Rank 0: INFO to stderr and
    ``<run_dir>/<filename>``; every rank: INFO to its own ``<run_dir>/logs/<stem>_rank<r>.log``;
    other ranks write to stderr only errors and :data:`RANK_LOCAL` warnings (one line per event,
    not one per rank). ``to_file=False`` (or no ``run_dir``): stderr only (before the resume
    checks allow writing into the run dir; ``geosem eval``)."""
    from devices import dist_env

    rank = dist_env().rank
    LOG.handlers.clear()
    LOG.propagate = False
    LOG.setLevel(logging.INFO)
    fmt = log_format(rank)
    stream = StderrHandler()
    stream.setFormatter(fmt)
    if not is_main:
        stream.addFilter(_EventFilter())
    LOG.addHandler(stream)
    if to_file and run_dir is not None:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        files = [Path(run_dir) / "logs" / f"{Path(filename).stem}_rank{rank}.log"]
        if is_main:
            files.insert(0, Path(run_dir) / filename)
        for path in files:
            path.parent.mkdir(parents=True, exist_ok=True)
            file = logging.FileHandler(path)
            file.setFormatter(fmt)
            LOG.addHandler(file)
    return LOG


def write_environment(run_dir: Path, device: str) -> Path:
    """``<run>/env.json``: the ``geosem env --json`` report for ``device`` plus the package version."""
    import json

    from devices.report import collect_report
    from geosem import __version__

    path = Path(run_dir) / "env.json"
    path.write_text(json.dumps({"geosem_version": __version__, **collect_report(device)}, indent=1))
    return path


class TBLogger:
    """SummaryWriter on the main process; a no-op on the others."""

    def __init__(self, log_dir: Path, enabled: bool):
        self.writer = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(log_dir))

    def scalars(self, values: dict[str, float], step: int) -> None:
        if self.writer is None:
            return
        for k, v in values.items():
            self.writer.add_scalar(k, float(v), step)

    def images(self, pred: dict, batch: dict, grid: BEVGrid, step: int) -> None:
        if self.writer is None or "desc_grd" not in pred or "desc_sat" not in pred:
            return
        if not (torch.isfinite(pred["desc_grd"][:1]).all() and torch.isfinite(pred["desc_sat"][:1]).all()):
            return  # non-finite descriptors (a skipped step): nothing to show, and the SVD would fail
        with torch.no_grad():
            for name, img in visualise(pred, batch, grid).items():
                self.writer.add_image(name, img.clamp(0, 1), step, dataformats="CHW")

    def sample_figures(self, tag: str, samples: list[dict], step: int) -> None:
        """``<tag>_<k>``: the :func:`geosem.viz.sample_figure` of each sample (image, tile with the
        ground-truth and predicted poses, matching heatmap), rendered at 100 dpi (800 x 700 px)."""
        if self.writer is None or not samples:
            return
        from geosem import viz

        for k, s in enumerate(samples):
            img = viz.figure_array(viz.sample_figure(s))
            self.writer.add_image(f"{tag}_{k}", img, step, dataformats="CHW")

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _pca3(*maps: torch.Tensor) -> list[torch.Tensor]:
    """Shared 3-D PCA colours of ``[D, h, w]`` maps -> ``[3, h, w]`` in [0, 1]."""
    flat = torch.cat([m.flatten(1).T for m in maps]).float()  # [N, D]
    centred = flat - flat.mean(0)
    _, _, v = torch.linalg.svd(centred, full_matrices=False)
    proj = centred @ v[:3].T  # [N, 3]
    lo, hi = proj.min(0).values, proj.max(0).values
    proj = (proj - lo) / (hi - lo).clamp_min(1e-6)
    out, start = [], 0
    for m in maps:
        n = m.shape[1] * m.shape[2]
        out.append(proj[start:start + n].T.reshape(3, m.shape[1], m.shape[2]))
        start += n
    return out


def _sample_grid_metres(sat_hw: tuple[int, int], mpp: float) -> torch.Tensor:
    """Satellite ``(east, north)`` metres of every pixel centre ``[H, W, 2]``."""
    h, w = sat_hw
    r, c = torch.arange(h) + 0.5, torch.arange(w) + 0.5
    rc = torch.stack(torch.meshgrid(r, c, indexing="ij"), -1)
    return SatelliteCanvas(h, w, mpp).to_metres(rc)


def visualise(pred: dict, batch: dict, grid: BEVGrid) -> dict[str, torch.Tensor]:
    sat = batch["sat"][0].detach().float().cpu()  # [3, H, W]
    d_grd = pred["desc_grd"][0].detach().float().cpu()  # [D, n, n]
    d_sat = pred["desc_sat"][0].detach().float().cpu()  # [D, n, n]
    h, w = sat.shape[-2:]
    r, c = grid.metres_to_cell(torch.zeros(2)).round().long().tolist()  # the camera's cell
    scores = torch.einsum("d,dhw->hw", d_grd[:, r, c], d_sat) / 0.1
    heat = scores.flatten().softmax(0).view_as(scores)
    heat = F.interpolate((heat / heat.max())[None, None], size=(h, w), mode="bilinear")[0, 0]
    overlay = sat * 0.6
    overlay[0] = (overlay[0] + heat).clamp(0, 1)
    col_grd, col_sat = _pca3(d_grd, d_sat)
    mpp = float(batch["sat_mpp"][0])
    xy_sat = _sample_grid_metres((h, w), mpp)  # [H, W, 2]
    T = SE2.from_yaw_t(batch["gt_yaw_deg"][:1].float().cpu(), batch["gt_xy_m"][:1].float().cpu())
    xy_grd = T.inverse().apply(xy_sat.reshape(1, -1, 2)).reshape(1, h, w, 2)
    lifted = F.grid_sample(col_grd[None], grid.to_normalised(xy_grd), align_corners=True,
                           padding_mode="zeros")[0]
    sat_cols = F.interpolate(col_sat[None], size=(h, w), mode="nearest")[0]
    return {"images/match_heatmap": overlay, "images/bev_over_sat": torch.cat([sat_cols, lifted], -1)}

"""Pose prediction from a model's ``pred`` dict (any back end producing the contract keys).

``pred``: ``desc_sat [B, D, n_s, n_s]``, ``desc_grd [B, D, n, n]``, ``valid_sat [B, n_s, n_s]``,
``valid_grd [B, n, n]``, ``dustbin []``; optional (the ``viewbridge`` back end):
``match_logits [B, Ns, Ng]`` (refined logits, used instead of ``<d_s, d_g> / T``),
``dustbin_sat [B, Ns]`` / ``dustbin_grd [B, Ng]`` (adaptive dustbin) and ``mass_grd [B, n, n]``
(ground column mass: weights correspondence sampling and alignment, ``P_pose = P * m_g``).
``batch``: ``sat [B, 3, Hs, Ws]``, ``sat_mpp [B]``.
Ground cells are in metres through :class:`BEVGrid` (``cfg.model.grid``), satellite cells
through ``SatelliteCanvas(Hs, Ws, sat_mpp_b).cell_centres_m(n_s)`` per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from geosem.geometry import BEVGrid, SatelliteCanvas
from geosem.matching import dual_softmax, match_scores, sample_correspondences
from geosem.pose.procrustes import weighted_procrustes
from geosem.pose.ransac import ransac_pose


def require(mapping, key: str, where: str) -> torch.Tensor:
    """``mapping[key]`` or a ValueError naming the missing key and the keys present."""
    if key not in mapping:
        raise ValueError(f"{where}: missing key '{key}'; present: {', '.join(sorted(mapping))}")
    return mapping[key]


def sat_canvas(batch) -> SatelliteCanvas:
    """The batch's tile canvas with per-sample metres per pixel (``mpp`` is a ``[B, 1]`` tensor,
    which broadcasts through every canvas method over ``[B, N, 2]`` points)."""
    sat = require(batch, "sat", "batch")
    mpp = torch.as_tensor(require(batch, "sat_mpp", "batch"), dtype=torch.float32, device=sat.device)
    return SatelliteCanvas(int(sat.shape[-2]), int(sat.shape[-1]), mpp.reshape(-1, 1))


def sat_cell_centres(batch, n_sat: int) -> torch.Tensor:
    """Metric ``(east, north)`` of every satellite cell per sample: ``[B, n_sat * n_sat, 2]``.

    ``to_metres`` is linear in ``mpp``, so the unit-mpp canvas scaled per sample is exactly
    ``SatelliteCanvas(Hs, Ws, sat_mpp_b).cell_centres_m(n_sat)``.
    """
    canvas = sat_canvas(batch)
    unit = SatelliteCanvas(canvas.height, canvas.width, 1.0).cell_centres_m(n_sat)
    return unit.reshape(1, -1, 2).to(canvas.mpp.device) * canvas.mpp[:, :, None]


@dataclass
class MatchContext:
    """Everything the solvers and the base losses share for one batch."""

    logits: torch.Tensor  # [B, Ns, Ng] raw matching logits
    P: torch.Tensor  # [B, Ns, Ng] dual-softmax probabilities
    valid_sat: torch.Tensor  # [B, Ns] bool
    valid_grd: torch.Tensor  # [B, Ng] bool
    xy_sat: torch.Tensor  # [B, Ns, 2] satellite-frame metres of the satellite cells
    xy_grd: torch.Tensor  # [B, Ng, 2] ground-frame metres of the ground cells
    grid: BEVGrid
    canvas: SatelliteCanvas  # mpp [B, 1]
    n_sat: int
    mass_grd: torch.Tensor | None = None  # [B, Ng] ground mass weighting sampling and alignment

    @property
    def P_pose(self) -> torch.Tensor:
        """``P`` for the pose solvers: ``P * m_g`` with a ground mass, else ``P`` (``[B, Ns, Ng]``)."""
        return self.P if self.mass_grd is None else self.P * self.mass_grd[:, None, :]


def match_context(pred, batch, cfg) -> MatchContext:
    """Logits, ``P`` and cell coordinates of a batch (FP32). ``pred["xy_grd"] [B, Ng, 2]``, when a
    back end gives it, replaces ``model.grid``'s ground cell centres."""
    desc_sat = require(pred, "desc_sat", "pred").float()
    desc_grd = require(pred, "desc_grd", "pred").float()
    b, _, n_sat, _ = desc_sat.shape
    grid = BEVGrid(**cfg.model.grid)
    if tuple(desc_grd.shape[-2:]) != grid.shape:
        raise ValueError(f"pred['desc_grd'] is {tuple(desc_grd.shape)}; "
                         f"expected [B, D, {grid.rows}, {grid.n}] (model.grid.n, front_only)")
    if "match_logits" in pred:
        logits = pred["match_logits"].float()
    else:
        logits = match_scores(desc_sat.flatten(2), desc_grd.flatten(2), cfg.model.temperature)
    valid_sat = require(pred, "valid_sat", "pred").reshape(b, -1).bool()
    valid_grd = require(pred, "valid_grd", "pred").reshape(b, -1).bool()
    db_s, db_g = pred.get("dustbin_sat"), pred.get("dustbin_grd")
    P = dual_softmax(logits, valid_sat, valid_grd, require(pred, "dustbin", "pred").float(),
                     None if db_s is None else db_s.float(), None if db_g is None else db_g.float())
    if "xy_grd" in pred:  # per-sample ground cells (DenseFlow's model.denseflow.extent: tile)
        xy_grd = pred["xy_grd"].float().reshape(b, -1, 2)
    else:
        xy_grd = grid.cell_centres_m().reshape(1, -1, 2).to(logits.device).expand(b, -1, -1)
    mass = pred.get("mass_grd")
    mass = None if mass is None else mass.float().reshape(b, -1)
    return MatchContext(logits, P, valid_sat, valid_grd, sat_cell_centres(batch, n_sat), xy_grd,
                        grid, sat_canvas(batch), n_sat, mass)


def sampled_procrustes(ctx: MatchContext, num: int, generator=None):
    """``num`` correspondences drawn from ``ctx.P_pose`` + weighted Procrustes (weights: its values).

    Returns ``(T_sat_from_grd, ok [B], idx_s [B, num], idx_g [B, num], weight [B, num])``.
    """
    idx_s, idx_g, w = sample_correspondences(ctx.P_pose, min(num, ctx.P[0].numel()), generator)
    s = ctx.xy_sat.gather(1, idx_s[..., None].expand(-1, -1, 2))
    g = ctx.xy_grd.gather(1, idx_g[..., None].expand(-1, -1, 2))
    T, ok = weighted_procrustes(g, s, w)
    return T, ok, idx_s, idx_g, w


def predict_pose(pred, batch, cfg, ransac: bool, generator: torch.Generator | None = None):
    """``(SE2 T_sat_from_grd, ok [B])``: matching -> ``P`` -> Procrustes or RANSAC."""
    ctx = match_context(pred, batch, cfg)
    if not ransac:
        T, ok, *_ = sampled_procrustes(ctx, cfg.model.num_correspondences, generator)
        return T, ok
    e = cfg.eval
    return ransac_pose(
        ctx.P_pose, ctx.xy_sat, ctx.xy_grd, rounds=e.ransac_rounds, matches=e.ransac_matches,
        hypotheses=e.ransac_hypotheses, threshold_m=e.ransac_threshold_m,
        refine_iters=e.ransac_refine_iters, refine_threshold_m=e.ransac_refine_threshold_m,
        generator=generator, sampler=e.ransac_sampler, minimal_sets=e.ransac_minimal_sets,
        refine_mode=e.ransac_refine,
    )

"""Same-class hard negatives (paper eq. hard-negative-loss, Appendix B.4 eq.
directional-hard-negative).

For direction ``X -> Y`` every cell of X is a candidate anchor ``a`` (fixed shape, masked):

- positive ``s_a^+``: the *bilinear soft positive*, the matching logits of ``a`` bilinearly
  interpolated at ``a``'s ground-truth continuous position in Y's grid (all four neighbours
  must be valid cells; an anchor whose position falls outside Y's grid is excluded);
- negatives ``N_a``: the ``topk`` (32) largest logits among Y cells of the anchor's class
  (``argmax`` of the BEV target semantics) with class confidence ``>= min_confidence``,
  outside a Chebyshev radius of ``radius`` cells around the positive's nearest cell (which
  contains all four bilinear neighbours). Missing candidates are masked with a finite
  ``-1e9`` before ``topk`` and contribute ``exp(-1e9) = 0``;
- anchors need a confident class themselves (``>= min_confidence``; without one
  "same-class" is undefined) and are weighted by ``alpha = visibility x confidence``.

``L = sum_a alpha_a [logsumexp(s_a^+, s_{a,n}^-) - s_a^+] / sum_a alpha_a``, both sums over the
global batch (:mod:`geosem.losses.reduce`; ``alpha`` comes from the targets and carries no gradient).
"""

from __future__ import annotations

import torch

from geosem.losses.reduce import pooled_ratio
from geosem.matching import NEG


def grid_shape(n: int | tuple[int, int]) -> tuple[int, int]:
    """``(rows, cols)`` of an ``n x n`` grid (an int) or of a ``(rows, cols)`` grid."""
    return (int(n), int(n)) if isinstance(n, int) else (int(n[0]), int(n[1]))


def bilinear_neighbours(
    pos: torch.Tensor, n: int | tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat indices ``[B, A, 4]``, weights ``[B, A, 4]`` and ``inside [B, A]`` of the bilinear
    neighbours of continuous ``(row, col)`` positions ``pos [B, A, 2]`` on an ``n x n`` grid, or a
    ``(rows, cols)`` one (integers are cell centres)."""
    rows, cols = grid_shape(n)
    hi = pos.new_tensor([rows - 1, cols - 1])
    inside = ((pos >= 0) & (pos <= hi)).all(-1)
    p = torch.minimum(pos.clamp_min(0), hi)
    p0 = torch.minimum(p.floor(), (hi - 1).clamp_min(0))
    f = p - p0
    r0, c0 = p0[..., 0].long(), p0[..., 1].long()
    fr, fc = f[..., 0], f[..., 1]
    top, bottom = r0 * cols + c0, (r0 + 1) * cols + c0
    idx = torch.stack([top, top + 1, bottom, bottom + 1], -1)
    w = torch.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], -1)
    return idx, w, inside


def gather_cells(field: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``field [B, N]`` at ``idx [B, A, k]`` -> ``[B, A, k]``."""
    b = field.shape[0]
    return field.gather(1, idx.reshape(b, -1)).reshape(idx.shape)


def outside_radius(pos: torch.Tensor, n: int | tuple[int, int], radius: int) -> torch.Tensor:
    """``[B, A, rows * cols]``: cell farther than ``radius`` (Chebyshev) from ``round(pos)``."""
    rows, cols = grid_shape(n)
    centre = torch.minimum(pos.clamp_min(0), pos.new_tensor([rows - 1, cols - 1])).round()
    cells = torch.arange(rows * cols, device=pos.device)
    r, c = (cells // cols).float(), (cells % cols).float()
    cheb = torch.maximum((r - centre[..., 0:1]).abs(), (c - centre[..., 1:2]).abs())
    return cheb > radius


def directional_hn(
    logits: torch.Tensor, pos: torch.Tensor, n_y: int | tuple[int, int], valid_y: torch.Tensor,
    anchor_ok: torch.Tensor, alpha: torch.Tensor, anchor_cls: torch.Tensor,
    cand_cls: torch.Tensor, cand_ok: torch.Tensor, topk: int = 32, radius: int = 1,
) -> torch.Tensor:
    """One direction of eq. directional-hard-negative.

    ``logits [B, A, Ny]`` (anchor rows, Y-cell columns), ``pos [B, A, 2]`` continuous positions
    in Y's ``n_y x n_y`` (or ``(rows, cols)``) grid, ``valid_y [B, Ny]``,
    ``anchor_ok / alpha / anchor_cls [B, A]``,
    ``cand_cls / cand_ok [B, Ny]`` (``cand_ok``: valid and confident).
    """
    idx, w, inside = bilinear_neighbours(pos, n_y)
    s_pos = (logits.gather(2, idx) * w).sum(-1)  # [B, A]
    pos_ok = inside & gather_cells(valid_y.float(), idx).min(-1).values.bool()
    mask = (anchor_cls[:, :, None] == cand_cls[:, None, :]) & cand_ok[:, None, :]
    mask = mask & outside_radius(pos, n_y, radius)
    neg = torch.where(mask, logits, torch.full_like(logits, NEG))
    top = neg.topk(min(topk, neg.shape[-1]), dim=-1).values
    lse = torch.logsumexp(torch.cat([s_pos[..., None], top], dim=-1), dim=-1)
    a = torch.where(anchor_ok & pos_ok, alpha, torch.zeros_like(alpha))
    return pooled_ratio((a * (lse - s_pos)).sum(), a.sum(), floor=1e-8)


def semantic_class(target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Class ``argmax`` and confidence ``max`` of soft targets ``[B, C, H, W]`` -> ``[B, H*W]`` each."""
    conf, cls = target.flatten(2).max(dim=1)
    return cls, conf

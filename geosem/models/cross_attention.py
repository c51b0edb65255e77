"""FG^2's ground branch (lifting ``fg2_cross_attention``, the FG^2-dagger model).

Learned BEV queries ``[n*n, C]`` pass through ``model.fg2_blocks`` post-norm blocks, each
(FG^2 ``models/model_vigor.py``, ``models/modules.py``):

1. deformable self-attention over the ``n x n`` BEV (reference point = the cell centre),
   ``x = LN(x + SA(x))``;
2. deformable cross-attention into the ground feature map at the projected reference point of
   every query height ``k`` (``geosem.geometry`` cameras through ``Lifter.grid_for``: panoramas
   wrap at the seam, pinhole images use ``K``), giving ``o_k``; a ``Linear(C, 1)`` scores each
   height, softmax over the valid heights ``w_k``; ``x = LN(x + sum_k w_k o_k)``;
3. FFN ``Linear(C, C_ff) - ReLU - Linear(C_ff, C)``, ``x = LN(x + FFN(x))``.

Departures from FG^2's code, none changing what is computed except where said:
- the BEV queries are a registered ``nn.Parameter`` (FG^2: ``nn.Parameter(...).to(device)``, a
  plain tensor never trained nor saved);
- mmcv's attention adds the query inside and FG^2 adds it again (``2 x + a``); under the
  following LayerNorm that equals ``x + a / 2``, i.e. a rescaled output projection, so one
  residual is used;
- the height logit of ``q + o_k`` (FG^2) differs from that of ``o_k`` by a term that is the same
  for every height and cancels in the softmax, so the logits are computed from ``o_k`` through
  the folded vector ``w_p W_o`` (no per-height output projection: ``sum_k w_k o_k =
  W_o sum_k w_k a_k + b_o``); for the same reason the height ``Linear(C, 1)`` has no bias
  (FG^2's would never receive a gradient): ``C`` parameters instead of ``C + 1``;
- dropout (``model.fg2_dropout``, mmcv's 0.1) acts on the summed cross-attention output, not on
  each height before its logit;
- reference points are cell centres ``(i + 0.5) / n`` (FG^2: ``linspace(0, 1, n)``) and the
  camera projection is computed for the feature map actually given (FG^2 fixed its size from
  the config); invalid (pinhole) heights are masked out of the softmax (FG^2: none).

Memory: the heights are read ``model.lift_chunk`` at a time (0 = auto, the same budget as the
lifting) and, with several chunks, each chunk's reads are recomputed in backward
(``model.lift_checkpoint``); the per-height reads before the point sum are never stored whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from geosem.geometry import BEVGrid
from geosem.models.deformable import DeformableAttention
from geosem.models.lifting import CHUNK_BUDGET, Lifter, LiftGrid
from geosem.models.registry import LIFTINGS


@dataclass
class CrossContext:
    """The ground feature map as every block reads it."""

    tokens: torch.Tensor  # [B, h*w, C] row-major
    hw: tuple[int, int]
    ref_px: torch.Tensor  # [B, N, n_z, 2] projected query heights, pixels (x, y)
    valid: torch.Tensor  # [B, N, n_z] bool
    wrap: bool  # panorama: reads wrap horizontally
    chunks: list[tuple[int, int]]  # height chunks read at a time
    recompute: bool  # recompute each chunk in backward


class HeightCrossAttention(nn.Module):
    """Deformable cross-attention at every query height + FG^2's ``Linear(C, 1)`` height softmax."""

    def __init__(self, dim: int, heads: int, points: int) -> None:
        super().__init__()
        self.attn = DeformableAttention(dim, heads, points)
        self.height = nn.Linear(dim, 1, bias=False)  # FG^2's has a bias; it cancels in the softmax

    def _reads(self, query: torch.Tensor, ctx: CrossContext) -> torch.Tensor:
        """Reads of every height before the output projection: ``[B, N, n_z, C]``."""
        value = self.attn.values(ctx.tokens, ctx.hw)
        off, attn = self.attn.offsets_and_weights(query)
        parts = []
        for k0, k1 in ctx.chunks:
            args = (value, ctx.ref_px[:, :, k0:k1], off, attn)
            if ctx.recompute and torch.is_grad_enabled():
                parts.append(checkpoint(self.attn.read, *args, ctx.wrap, use_reentrant=False))
            else:
                parts.append(self.attn.read(*args, ctx.wrap))
        return torch.cat(parts, dim=2)

    def forward(self, query: torch.Tensor, ctx: CrossContext) -> tuple[torch.Tensor, torch.Tensor]:
        """``query [B, N, C]`` -> ``(sum_k w_k o_k [B, N, C], w [B, N, n_z])``."""
        a = self._reads(query, ctx)
        w_o, b_o = self.attn.output_proj.weight, self.attn.output_proj.bias
        fold = self.height.weight @ w_o  # [1, C]: height(output_proj(a)) = a . fold + const
        logits = a @ fold[0]  # + height(b_o), the same for every height: cancels in the softmax
        logits = logits.masked_fill(~ctx.valid, -1e9)
        w = logits.softmax(dim=-1) * ctx.valid.to(logits.dtype)
        agg = torch.einsum("bnkc,bnk->bnc", a, w)
        return agg @ w_o.t() + b_o * w.sum(-1, keepdim=True), w


class SampleDropout(nn.Dropout):
    """Dropout whose mask of sample ``b`` is drawn from that sample's own generator inside
    :func:`geosem.losses.reduce.sample_draws` (the trainer keys it by run seed, step and dataset
    index), so a sample drops the same units on any number of processes and at any position in
    the batch; elsewhere (evaluation mode aside) it is ``nn.Dropout``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from geosem.losses.reduce import op_generators

        if not self.training or self.p == 0:
            return x
        gens = op_generators(x.shape[0], x.device)
        if gens is None:
            return super().forward(x)
        if self.p >= 1:
            return torch.zeros_like(x)
        keep = torch.stack([torch.rand(x.shape[1:], generator=g, device=x.device) >= self.p for g in gens])
        return x * keep.to(x.dtype) / (1.0 - self.p)


class FG2Block(nn.Module):
    """Self-attention over the BEV, cross-attention over the heights, FFN; post-norm."""

    def __init__(self, dim: int, heads: int, points: int, ffn_hidden: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = DeformableAttention(dim, heads, points)
        self.norm1 = nn.LayerNorm(dim)
        self.cross_attn = HeightCrossAttention(dim, heads, points)
        self.norm2 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_hidden), nn.ReLU(), nn.Linear(ffn_hidden, dim))
        self.norm3 = nn.LayerNorm(dim)
        self.drop = SampleDropout(dropout)

    def forward(
        self, x: torch.Tensor, bev_ref: torch.Tensor, shape: tuple[int, int], ctx: CrossContext
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, rows*cols, C]``, ``bev_ref [B, rows*cols, 2]``, ``shape = (rows, cols)`` of the BEV
        -> ``(x [B, rows*cols, C], w [B, rows*cols, n_z])``."""
        x = self.norm1(x + self.drop(self.self_attn(x, x, tuple(shape), bev_ref)))
        ca, w = self.cross_attn(x, ctx)
        x = self.norm2(x + self.drop(ca))
        return self.norm3(x + self.ffn(x)), w


@LIFTINGS.register("fg2_cross_attention")
class FG2CrossAttentionLifting(nn.Module):
    """``(lifter, F_G [B, C, h, w], lg, likelihood) -> (F_BEV [B, C, rows, n], w [B, rows, n, n_z])``;
    ``w`` is the last block's height softmax (FG^2's ``height_index`` is its argmax)."""

    has_context = True  # the blocks are the BEV context: no planar blocks after it
    needs_radial = False

    def __init__(self, cfg_model: Any, channels: int, grid: BEVGrid) -> None:
        super().__init__()
        if str(cfg_model.height_mode) != "learned_softmax":
            raise ValueError(
                "model.lifting=fg2_cross_attention weights the heights with its own learned softmax; "
                f"set model.height_mode=learned_softmax (got {cfg_model.height_mode!r})"
            )
        c, (rows, cols) = int(channels), grid.shape
        blocks, heads, points = int(cfg_model.fg2_blocks), int(cfg_model.fg2_heads), int(cfg_model.fg2_points)
        if blocks < 1 or points < 1:
            raise ValueError(f"model.fg2_blocks and model.fg2_points must be >= 1, got {blocks}, {points}")
        self.shape, self.cells, self.n_z = (rows, cols), rows * cols, grid.n_z
        self.chunk, self.use_checkpoint = int(cfg_model.lift_chunk), bool(cfg_model.lift_checkpoint)
        self.queries = nn.Parameter(torch.rand(rows * cols, c))  # FG^2's init (torch.rand), registered here
        hidden = int(round(c * float(cfg_model.fg2_ffn_ratio)))
        self.blocks = nn.ModuleList(
            FG2Block(c, heads, points, hidden, float(cfg_model.fg2_dropout)) for _ in range(blocks)
        )
        r, q = torch.meshgrid(torch.arange(rows, dtype=torch.float32) + 0.5,
                              torch.arange(cols, dtype=torch.float32) + 0.5, indexing="ij")
        self.register_buffer("bev_ref", torch.stack([q, r], -1).reshape(rows * cols, 2), persistent=False)

    def _chunks(self, b: int, c: int) -> list[tuple[int, int]]:
        per_height = b * c * self.cells * self.blocks[0].cross_attn.attn.points
        size = self.chunk or max(1, CHUNK_BUDGET // per_height)
        return [(k, min(k + size, self.n_z)) for k in range(0, self.n_z, size)]

    def forward(
        self, lifter: Lifter, feat: torch.Tensor, lg: LiftGrid, likelihood: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, c, h, w_ = feat.shape
        nn_ = self.cells
        chunks = self._chunks(b, c)
        ctx = CrossContext(
            tokens=feat.flatten(2).transpose(1, 2), hw=(h, w_),
            ref_px=lifter.reference_px(lg, (h, w_)), valid=lg.valid.reshape(b, nn_, self.n_z),
            wrap=lg.wrap, chunks=chunks, recompute=self.use_checkpoint and len(chunks) > 1,
        )
        x = self.queries[None].expand(b, -1, -1)
        bev_ref = self.bev_ref[None].expand(b, -1, -1)
        w = None
        for block in self.blocks:
            x, w = block(x, bev_ref, self.shape, ctx)
        bev = x.transpose(1, 2).reshape(b, c, *self.shape)
        return bev, w.reshape(b, *self.shape, self.n_z)


@LIFTINGS.register("viewbridge_cross_attention")
class ViewBridgeCrossAttentionLifting(FG2CrossAttentionLifting):
    """ViewBridge's learned panorama cross-attention (``model.backend: viewbridge``, ``variant:
    viewbridge``; our reconstruction, docs/model.md): the same learned BEV queries and
    ``model.fg2_blocks`` deformable self- / height cross-attention blocks as FG^2's lifting, but
    followed by the planar context blocks (``has_context = False``, ViewBridge keeps its planar
    context modules). ``w`` (the last block's height softmax) is the visible-surface height
    distribution the Surface Model reads."""

    has_context = False

"""Ground BEV branch: input projection, planar self-attention / FFN blocks, descriptor projection.

Every learned tensor is a registered parameter (FG^2's public code built its learned BEV
queries with ``nn.Parameter(...).to(device)``, which returns a plain tensor: unregistered,
untrained, unsaved). The 2-D position embedding here is an ``nn.Parameter`` attribute.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PlanarBlock(nn.Module):
    """Pre-norm transformer block over the ``n x n`` plane: ``x + MHSA(LN x)``, ``x + FFN(LN x)``.

    The ``qkv`` projection has a query bias ``q_bias`` and a value bias ``v_bias`` but no key
    bias (as BEiT / timm): a key bias adds ``q . b_k``, the same for every key, to a query's
    scores, which the softmax ignores, so its gradient is identically zero and Adam would only
    turn rounding noise into steps. Checkpoints with the old ``qkv.bias [3 dim]`` still load
    (:func:`geosem.models.legacy.upgrade_legacy_weights`: the key part is dropped, named in a log line)."""

    def __init__(self, dim: int, heads: int, ffn_ratio: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"model.planar_dim={dim} must be divisible by model.planar_heads={heads}")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)
        bound = 1.0 / dim**0.5  # nn.Linear's default bias initialisation
        self.q_bias = nn.Parameter(torch.empty(dim).uniform_(-bound, bound))
        self.v_bias = nn.Parameter(torch.empty(dim).uniform_(-bound, bound))
        self.attn_out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(round(dim * ffn_ratio))
        self.ffn = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, N, dim]`` -> ``[B, N, dim]``."""
        b, n, d = x.shape
        bias = torch.cat([self.q_bias, torch.zeros_like(self.q_bias), self.v_bias])
        qkv = F.linear(self.norm1(x), self.qkv.weight, bias)
        q, k, v = qkv.view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v)  # [B, heads, N, d / heads]
        x = x + self.attn_out(a.transpose(1, 2).reshape(b, n, d))
        return x + self.ffn(self.norm2(x))


class GroundBranch(nn.Module):
    """``F_BEV [B, C, rows, cols]`` -> ``Linear(C, dim)`` + learned position embedding -> planar
    blocks -> LayerNorm -> the descriptor projection ``proj`` -> L2-normalised ``desc_grd [B, D, rows,
    cols]``; ``shape`` = ``(rows, cols)`` (``BEVGrid.shape``) or ``n`` for ``n x n``."""

    def __init__(
        self, channels: int, shape: int | tuple[int, int], dim: int, blocks: int, heads: int,
        ffn_ratio: float, proj: nn.Module,
    ) -> None:
        super().__init__()
        self.shape = (int(shape), int(shape)) if isinstance(shape, int) else (int(shape[0]), int(shape[1]))
        self.inp = nn.Linear(channels, dim)
        cells = self.shape[0] * self.shape[1]
        self.pos = nn.Parameter(torch.zeros(1, cells, dim))  # learned 2-D position embedding
        nn.init.trunc_normal_(self.pos, std=0.02)
        self.blocks = nn.ModuleList([PlanarBlock(dim, heads, ffn_ratio) for _ in range(blocks)])
        self.norm = nn.LayerNorm(dim)
        self.proj = proj

    def forward(self, bev: torch.Tensor, gate: torch.Tensor | None = None) -> torch.Tensor:
        """``gate [B, rows, cols]`` (GS-ViewBridge's column mass) multiplies the features before the
        planar blocks (after the input projection and position embedding) and after them (after
        the LayerNorm, before the descriptor projection); None: no gating (GS-FG^2)."""
        b, c, rows, cols = bev.shape
        g = None if gate is None else gate.reshape(b, rows * cols, 1)
        x = self.inp(bev.flatten(2).transpose(1, 2)) + self.pos  # [B, rows*cols, dim]
        x = x if g is None else x * g
        for block in self.blocks:
            x = block(x)
        x = self.norm(x) if g is None else self.norm(x) * g
        return self.proj(x.transpose(1, 2).reshape(b, -1, rows, cols))


class GroundProjection(nn.Module):
    """A lifting that carries its own BEV context (``fg2_cross_attention``): only ``proj``."""

    def __init__(self, proj: nn.Module) -> None:
        super().__init__()
        self.proj = proj

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.proj(bev)


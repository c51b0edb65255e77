"""Radial head and radial likelihood (paper eq. radial-weight).

The head runs on the ground feature map (fed by the encoder's radial features: DINOv2 blocks
11 and 23, or cnn_small's blocks 3 and 4) and predicts, per feature pixel ``(u, v)``:

- ``surface_logit`` ``[B, 1, h, w]``: ``p_s = sigmoid(surface_logit)``, a surface exists on the ray;
- ``radial_logits`` ``[B, R, h, w]``: ``p_r(b | u, v) = softmax_b``, over ``R`` (64) bins with
  centres ``d_b = linspace(0, radial_max_m, R)`` (0-35 m; the same centres as the geometry
  loss, ``geosem.losses.geometry.radial_bin_centres``);
- ``depth_mean = sum_b p_r(b) d_b`` and ``depth_std = sqrt(sum_b p_r(b) (d_b - mean)^2)``:
  the uncertainty is the std of the predicted distribution (no separate sigma output).

``ell_ijk = p_s(pi(q)) * p~_r(r_ijk | pi(q))`` with ``r_ijk = ||q_ijk||`` (3-D norm) and ``p~_r``
the linear interpolation of the bin probabilities between bin centres, zero beyond
``radial_max_m`` (the last centre). Probability maps are sampled at ``pi(q)``
bilinearly (with the panorama wrap) before interpolating in ``r``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def bin_centres(bins: int, max_m: float) -> torch.Tensor:
    """``[R]`` bin centres ``linspace(0, max_m, R)`` (m)."""
    return torch.linspace(0.0, max_m, bins)


def interp_bins(probs: torch.Tensor, r: torch.Tensor, max_m: float) -> torch.Tensor:
    """``p~_r(r)``: bin probabilities ``[B, R, N]`` linearly interpolated at ``r [N]`` -> ``[B, N]``.

    Zero for ``r > max_m`` (the last centre).
    """
    b, bins, n = probs.shape
    if bins < 2:
        raise ValueError(f"model.radial_bins must be >= 2, got {bins}")
    t = (r / (max_m / (bins - 1))).clamp(0.0, bins - 1.0)
    i0 = t.floor().clamp(max=bins - 2).long()
    frac = (t - i0.to(t.dtype)).to(probs.dtype)
    p0 = probs.gather(1, i0.expand(b, 1, n)).squeeze(1)
    p1 = probs.gather(1, (i0 + 1).expand(b, 1, n)).squeeze(1)
    inside = (r <= max_m).to(probs.dtype)
    return ((1.0 - frac) * p0 + frac * p1) * inside


def radial_likelihood(
    surface_prob: torch.Tensor, bin_probs: torch.Tensor, r: torch.Tensor, max_m: float
) -> torch.Tensor:
    """Eq. radial-weight on sampled maps: ``[B, N] * p~([B, R, N], r [N])`` -> ``ell [B, N]``."""
    return surface_prob * interp_bins(bin_probs, r, max_m)


def _pad(x: torch.Tensor, wrap: bool) -> torch.Tensor:
    """Pad by one pixel: circular across the panorama seam when ``wrap``, zeros otherwise."""
    if wrap:
        return F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))
    return F.pad(x, (1, 1, 1, 1))


class RadialHead(nn.Module):
    """Per-input GroupNorm + 1x1 conv, summed; GELU; 3x3 conv (seam-aware); GELU; 1x1 -> 1 + R."""

    def __init__(self, in_channels: list[int], hidden: int, bins: int, max_m: float) -> None:
        super().__init__()
        if not in_channels:
            raise ValueError("the radial head needs at least one radial feature map from the encoder")
        self.norms = nn.ModuleList([nn.GroupNorm(1, c) for c in in_channels])
        self.inputs = nn.ModuleList([nn.Conv2d(c, hidden, 1) for c in in_channels])
        self.mid = nn.Conv2d(hidden, hidden, 3)
        self.out = nn.Conv2d(hidden, 1 + bins, 1)
        self.bins, self.max_m = int(bins), float(max_m)
        self.register_buffer("centres", bin_centres(bins, max_m), persistent=False)

    def forward(self, feats: list[torch.Tensor], wrap: bool) -> dict[str, torch.Tensor]:
        if len(feats) != len(self.inputs):
            raise ValueError(f"radial head built for {len(self.inputs)} feature maps, got {len(feats)}")
        # .contiguous(): CPU GroupNorm backward segfaults on some strided inputs (torch 2.13)
        x = sum(conv(norm(f.contiguous())) for f, norm, conv in zip(feats, self.norms, self.inputs))
        x = F.gelu(self.mid(_pad(F.gelu(x), wrap)))
        y = self.out(F.gelu(x))
        logits = y[:, 1:]
        probs = logits.softmax(dim=1)
        c = self.centres.view(1, -1, 1, 1)
        mean = (probs * c).sum(1, keepdim=True)
        var = (probs * (c - mean) ** 2).sum(1, keepdim=True)
        return {
            "surface_logit": y[:, :1],
            "radial_logits": logits,
            "radial_probs": probs,
            "depth_mean": mean,
            "depth_std": torch.sqrt(var + 1e-6),
        }

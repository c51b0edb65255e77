"""FG^2's architecture: deformable attention (vs a slow loop reference, gradients, the panorama
seam), the cross-attention lifting's reference points, parameter counts derived from the
architecture (per block, and the paper-size FG^2-dagger's ~60 M)."""

from __future__ import annotations

import math

import pytest
import torch

from geosem.config import load_config
from geosem.models.build import build_model
from geosem.models.cross_attention import FG2Block
from geosem.models.deformable import DeformableAttention, deformable_aggregate
from geosem.models.lifting import Lifter
from geosem.models.projectors import FG2Projector, LinearAttentionLayer, ResBlock
from geosem.models.testing import random_batch, tiny_config

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------ slow reference
def _bilinear(vmap: torch.Tensor, x: torch.Tensor, y: torch.Tensor, wrap: bool) -> torch.Tensor:
    """One read of ``vmap [D, h, w]`` at pixel ``(x, y)`` (centres at i + 0.5), zero outside,
    wrapping columns when ``wrap``: four explicit corner terms, no grid_sample, no padding."""
    _, h, w = vmap.shape
    fx, fy = x - 0.5, y - 0.5
    x0, y0 = int(math.floor(fx.item())), int(math.floor(fy.item()))
    ax, ay = fx - x0, fy - y0
    total = torch.zeros(vmap.shape[0], dtype=vmap.dtype)
    for xi, wx in ((x0, 1 - ax), (x0 + 1, ax)):
        for yi, wy in ((y0, 1 - ay), (y0 + 1, ay)):
            if not 0 <= yi < h:
                continue
            if wrap:
                xi = xi % w
            elif not 0 <= xi < w:
                continue
            total = total + wx * wy * vmap[:, yi, xi]
    return total


def _slow(value, loc, attn, wrap):
    b, heads, dh = value.shape[:3]
    n, k, p = loc.shape[2], loc.shape[3], loc.shape[4]
    rows = []
    for bi in range(b):
        for ni in range(n):
            for ki in range(k):
                for hi in range(heads):
                    acc = torch.zeros(dh, dtype=value.dtype)
                    for pi in range(p):
                        x, y = loc[bi, hi, ni, ki, pi]
                        acc = acc + attn[bi, hi, ni, pi] * _bilinear(value[bi, hi], x, y, wrap)
                    rows.append(acc)
    return torch.stack(rows).reshape(b, n, k, heads * dh)


def _inputs(seed=0, b=2, heads=2, dh=3, h=4, w=6, n=3, k=2, p=3):
    gen = torch.Generator().manual_seed(seed)
    value = torch.randn(b, heads, dh, h, w, generator=gen, dtype=torch.float64)
    x = torch.rand(b, heads, n, k, p, generator=gen, dtype=torch.float64) * (w + 4) - 2  # across the seam
    y = torch.rand(b, heads, n, k, p, generator=gen, dtype=torch.float64) * (h + 2) - 1
    attn = torch.rand(b, heads, n, p, generator=gen, dtype=torch.float64).softmax(-1)
    return value, torch.stack([x, y], -1), attn


@pytest.mark.parametrize("wrap", [False, True])
def test_deformable_matches_loop_reference(wrap):
    value, loc, attn = _inputs()
    torch.testing.assert_close(deformable_aggregate(value, loc, attn, wrap), _slow(value, loc, attn, wrap))


@pytest.mark.parametrize("wrap", [False, True])
def test_deformable_gradient_matches_loop_reference(wrap):
    fast_in = [t.clone().requires_grad_(True) for t in _inputs(seed=1)]
    slow_in = [t.detach().clone().requires_grad_(True) for t in fast_in]
    gen = torch.Generator().manual_seed(2)
    out_fast = deformable_aggregate(*fast_in, wrap)
    probe = torch.randn(out_fast.shape, generator=gen, dtype=torch.float64)
    (out_fast * probe).sum().backward()
    (_slow(*slow_in, wrap) * probe).sum().backward()
    for name, a, b in zip(("value", "loc", "attn"), fast_in, slow_in):
        torch.testing.assert_close(a.grad, b.grad, msg=name)


def test_deformable_gradcheck():
    value, loc, attn = (t.requires_grad_(True) for t in _inputs(seed=3, b=1, n=2, k=1, p=2, dh=2))
    assert torch.autograd.gradcheck(lambda v, l, a: deformable_aggregate(v, l, a, True), (value, loc, attn))


def _one_read(vmap, x, y, wrap):
    value = vmap[None, None]  # [1, 1, D, h, w]
    loc = torch.tensor([[x, y]], dtype=vmap.dtype).reshape(1, 1, 1, 1, 1, 2)
    return deformable_aggregate(value, loc, torch.ones(1, 1, 1, 1, dtype=vmap.dtype), wrap)[0, 0, 0]


def test_reads_wrap_across_the_panorama_seam():
    h, w = 3, 8
    ramp = torch.arange(w, dtype=torch.float64).expand(1, h, w).clone()  # column index
    # at the seam (x = 0): halfway between the last and the first column; zero padding halves it
    assert _one_read(ramp, 0.0, 1.5, True).item() == pytest.approx((w - 1 + 0) / 2)
    assert _one_read(ramp, 0.0, 1.5, False).item() == pytest.approx(0.0)
    # past the seam on either side: periodic with the width
    for x in (0.3, 2.7, 7.9):
        for shift in (-w, w, 2 * w):
            expect = _one_read(ramp, x, 1.5, True).item()
            assert _one_read(ramp, x + shift, 1.5, True).item() == pytest.approx(expect)
    ones = torch.ones(1, h, w, dtype=torch.float64)
    assert _one_read(ones, -5.2, 1.5, True).item() == pytest.approx(1.0)  # no zero reads past the seam
    assert _one_read(ones, -5.2, 1.5, False).item() == 0.0


@pytest.mark.parametrize("camera", ["equirect", "pinhole"])
def test_cross_attention_reference_points_are_the_lifting_samples(camera):
    """A zero-offset read at ``Lifter.reference_px`` equals the lifting's sample of the same map
    (same camera code; the panorama seam handled the same way)."""
    cfg = tiny_config("cnn_small", "learned_softmax")
    model = build_model(cfg)
    batch = random_batch(2, (32, 64), (32, 32), camera)
    feat = torch.randn(2, 5, 4, 8, dtype=torch.float32)
    lg = model.lifter.grid_for(batch, (4, 8), 2)
    f3d = model.lifter.lift(feat, lg)  # [B, C, n, n, n_z]
    ref = Lifter.reference_px(lg, (4, 8))  # [B, N, n_z, 2]
    b, n_q, n_z, _ = ref.shape
    loc = ref[:, None, :, :, None, :]  # one head, one point
    reads = deformable_aggregate(feat[:, None], loc, torch.ones(b, 1, n_q, 1), lg.wrap)  # [B, N, n_z, C]
    reads = reads * lg.valid.reshape(b, n_q, n_z, 1)
    expect = f3d.permute(0, 2, 3, 4, 1).reshape(b, n_q, n_z, -1)
    if camera == "equirect":  # the lifting clamps rows at the border; compare rows inside the map
        inside = ((ref[..., 1] >= 0.5) & (ref[..., 1] <= 3.5))[..., None]
        reads, expect = reads * inside, expect * inside
    torch.testing.assert_close(reads, expect, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------ parameter counts
def _n(module) -> int:
    return sum(p.numel() for p in module.parameters())


def _linear(i, o, bias=True):
    return i * o + (o if bias else 0)


def _deformable_count(c, heads, points):
    return 2 * _linear(c, c) + _linear(c, heads * points * 2) + _linear(c, heads * points)


def _block_count(c, heads, points, ffn):
    return (2 * _deformable_count(c, heads, points) + c  # self + cross attention, height Linear(C, 1)
            + _linear(c, ffn) + _linear(ffn, c) + 3 * 2 * c)  # FFN, three LayerNorms


def _res_count(a, b):
    return 9 * a * b + 9 * b * b + 2 * 2 * b + (a * b if a != b else 0)  # two convs, two BNs, shortcut


def _attn_layer_count(d):
    return 4 * d * d + (2 * d) * (2 * d) + (2 * d) * d + 2 * 2 * d


def _projector_count(c_in, dims, layers, out):
    widths = [c_in, *dims]
    return (sum(_res_count(a, b) for a, b in zip(widths[:-1], widths[1:]))
            + layers * _attn_layer_count(dims[-1]) + _res_count(dims[-1], out))


def test_block_parameter_counts_follow_the_architecture():
    assert _n(DeformableAttention(16, 2, 3)) == _deformable_count(16, 2, 3)
    assert _n(FG2Block(16, 2, 3, 24, 0.1)) == _block_count(16, 2, 3, 24)
    assert _n(ResBlock(8, 12)) == _res_count(8, 12) and _n(ResBlock(12, 12)) == _res_count(12, 12)
    assert _n(LinearAttentionLayer(16, 4)) == _attn_layer_count(16)
    assert _n(FG2Projector(24, [16, 8], 2, 2, 12)) == _projector_count(24, [16, 8], 2, 12)


def _paper_model(name):
    over = ["model.encoder.name=pointwise", "model.encoder.channels=1024", "model.encoder.trainable=false"]
    cfg = load_config(name, over)
    # built for real (about 2 s, 0.25 GB): the meta device trips over torch.linspace once
    # transformers' from_pretrained has run in the same process
    return cfg.model, build_model(cfg)


def _trainable(model):
    return sum(p.numel() for name, p in model.named_parameters() if not name.startswith("encoder."))


def _semantic_count(d, hidden, classes):
    return 2 * d + _linear(d, hidden) + _linear(hidden, classes)


def test_paper_fg2_dagger_has_fg2s_parameter_count():
    """FG^2's architecture (six 1024-wide blocks, 41x41 learned queries, two descriptor
    projections): about 60 M trainable parameters, derived here, not copied."""
    m, model = _paper_model("vigor_cross_unknown_fg2_dagger")
    c, n, d = 1024, m.grid.n, m.descriptor_dim
    assert (m.lifting, m.projector, m.fg2_blocks, m.fg2_heads, m.fg2_points) == (
        "fg2_cross_attention", "fg2", 6, 8, 4)
    assert list(m.proj_dims) == [512, 256, 128] and m.proj_attn_layers == 3 and n == 41
    blocks = m.fg2_blocks * _block_count(c, m.fg2_heads, m.fg2_points, int(c * m.fg2_ffn_ratio))
    projectors = 2 * _projector_count(c, list(m.proj_dims), m.proj_attn_layers, d)
    # no semantic head: FG^2-dagger has no semantic loss, and an unused head is not built (issue 24)
    expect = n * n * c + blocks + projectors + 1
    assert _trainable(model) == expect
    assert 55e6 < expect < 65e6, expect


def test_paper_gs_fg2_carries_the_fg2_projection():
    m, model = _paper_model("vigor_cross_unknown_gs_fg2")
    assert (m.lifting, m.projector) == ("sample", "fg2")
    dims, layers, d = list(m.proj_dims), m.proj_attn_layers, m.descriptor_dim
    assert _n(model.ground.proj) == _projector_count(m.planar_dim, dims, layers, d)
    assert _n(model.sat.proj) == _projector_count(1024, dims, layers, d)

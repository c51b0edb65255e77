"""No trainable parameter whose gradient is identically zero, in any back end / variant config.

A parameter (or part of one) whose true gradient is zero cannot learn; Adam then turns the float
rounding noise of its gradient into steps of up to ``lr`` (the old attention key bias: 1 vs 2
processes differed by 1.4e-4 there and nowhere else). Found so far and removed: the key third of
the planar blocks' ``qkv`` bias (a softmax ignores a bias added to every key's score), the biases
of DenseFlow's convolutions before an instance norm (the norm subtracts them) and the FG^2
family's semantic head under ``loss.semantic=false`` (it feeds the semantic loss only).

Detection, per variant (the shipped synthetic configs at tiny sizes, their real objective, three
random batches): a parameter whose accumulated |gradient| stays below 1e-5 of the model's largest
is a candidate (float rounding keeps an identically zero gradient from reading exactly 0); it is
then perturbed by a large random amount and the loss recomputed with the same per-sample draws.
A gradient that is only small moves the loss; an identically zero one leaves every loss term
within float rounding. Layers start from their default initialisation (see
:func:`zero_gradient_parameters`). Whole tensors: single elements of a tiny model often read
zero for a few batches (a ReLU unit dead on these inputs) without being structurally zero.
"""

from __future__ import annotations

import pytest
import torch

from devices import fp32_region
from geosem.config import load_config
from geosem.models.build import build_model
from geosem.models.testing import random_batch, random_targets, tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")

GRD, SAT = (32, 64), (32, 32)
DENSEFLOW = [
    "model.denseflow.widths=[8,8,16,16]",
    "model.denseflow.feat_dim=16",
    "model.denseflow.hidden_dim=16",
    "model.denseflow.context_dim=8",
    "model.denseflow.corr_levels=2",
    "model.denseflow.corr_radius=2",
    "model.denseflow.iters=2",
    "model.denseflow.refine_blocks=1",
    "model.denseflow.pose_start=0",
    "model.grid.extent=4.0",
]
VARIANTS = [
    "synth_gs_fg2",
    "synth_fg2_base",
    "synth_fg2_dagger",
    "synth_geo_fg2",
    "synth_sem_fg2",
    "synth_light_gs_fg2",
    "synth_light_fg2_dagger",
    "synth_viewbridge",
    "synth_gs_viewbridge",
    "synth_denseflow",
    "synth_gs_denseflow",
]
SMALL, INVARIANT = 1e-5, 1e-5


def _config(name: str):
    sizes = [o for o in tiny_overrides() if not o.startswith(("model.height_mode=", "model.projector="))]
    return load_config(
        name, sizes + (DENSEFLOW if "denseflow" in name else []) + ["train.mixed_precision=no"]
    )


def _batches(n: int = 3) -> list[dict]:
    out = []
    for seed in range(n):
        b = random_targets(random_batch(2, GRD, SAT, seed=seed), GRD, SAT, seed=seed)
        b["_draw_seed"] = torch.tensor([11 * seed + 1, 11 * seed + 2])  # the same draws on every recompute
        out.append(b)
    return out


def _terms(model, batch) -> dict[str, torch.Tensor]:
    """The loss terms; torch's global RNG seeded first (the same dropout masks: FG^2's lifting)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1234)
        pred = model(batch)
        with fp32_region(pred, device=torch.device("cpu")) as p32:
            return model.loss(p32, batch)


def _moved(model, batches, ref) -> bool:
    """Does any loss term of any batch differ from ``ref`` by more than float rounding?"""
    for b, r in zip(batches, ref):
        now = _terms(model, b)
        if any(float((now[k] - v).abs()) > INVARIANT * max(1e-3, float(v.abs())) for k, v in r.items()):
            return True
    return False


def zero_gradient_parameters(model, batches) -> list[str]:
    """The names of the trainable parameters with an identically zero gradient (see the module
    docstring). Every layer is reset to its default initialisation first: a layer initialised
    near zero (the adaptive dustbin's last, std 1e-3) scales the gradients of the layers before it
    down to float-noise size without making them structurally zero."""
    for m in model.modules():
        if hasattr(m, "reset_parameters"):
            m.reset_parameters()
    model.train()
    grads = {n: torch.zeros_like(p) for n, p in model.named_parameters() if p.requires_grad}
    for b in batches:
        model.zero_grad(set_to_none=True)
        _terms(model, b)["total"].backward()
        for n, p in model.named_parameters():
            if n in grads and p.grad is not None:
                grads[n] = torch.maximum(grads[n], p.grad.detach().abs())
    top = max(float(g.max()) for g in grads.values())
    params = dict(model.named_parameters())
    found = []
    with torch.no_grad():
        ref = [{k: v.detach().clone() for k, v in _terms(model, b).items()} for b in batches]
        assert not _moved(model, batches, ref), "the loss does not repeat: the check would find nothing"
        gen = torch.Generator().manual_seed(0)
        for n, g in grads.items():
            if float(g.max()) > SMALL * top:
                continue
            p = params[n]
            saved = p.detach().clone()
            scale = max(1.0, float(saved.abs().max()))
            p.add_(torch.randn(p.shape, generator=gen) * scale)
            moved = _moved(model, batches, ref)
            p.copy_(saved)
            if not moved:
                found.append(n)
    return found


@pytest.mark.slow  # about 5 s per variant on 2 cores
@pytest.mark.parametrize("variant", VARIANTS)
def test_no_parameter_has_an_identically_zero_gradient(variant):
    torch.manual_seed(0)
    model = build_model(_config(variant))
    assert zero_gradient_parameters(model, _batches()) == []


def test_the_check_finds_a_fused_key_bias_and_an_unused_head():
    """The detector itself: a key bias added back to a planar block, and a head outside the loss."""
    torch.manual_seed(0)
    model = build_model(_config("synth_gs_fg2"))
    block = model.ground.blocks[0]
    block.k_bias = torch.nn.Parameter(torch.randn(block.q_bias.shape))
    block.forward = _with_key_bias(block)
    model.unused = torch.nn.Linear(3, 3)
    found = zero_gradient_parameters(model, _batches(2))
    assert found == ["ground.blocks.0.k_bias", "unused.weight", "unused.bias"]


def _with_key_bias(block):
    import torch.nn.functional as F

    def forward(x):
        b, n, d = x.shape
        bias = torch.cat([block.q_bias, block.k_bias, block.v_bias])
        q, k, v = (
            F.linear(block.norm1(x), block.qkv.weight, bias)
            .view(b, n, 3, block.heads, -1)
            .permute(2, 0, 3, 1, 4)
        )
        x = x + block.attn_out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))
        return x + block.ffn(block.norm2(x))

    return forward

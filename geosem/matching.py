"""Dense matching between satellite and ground descriptor fields (FG^2 style).

Shapes: ``Ns`` satellite cells and ``Ng`` ground cells (flattened ``n x n`` grids, row-major),
``D`` descriptor channels. Everything is FP32, batched and fixed-shape: invalid cells are
masked with a large negative *finite* value (:data:`NEG`) so that no softmax ever sees a row
of ``-inf`` (which would give NaN), and sampling uses the Gumbel-top-k trick instead of
``multinomial`` so its output shape never depends on the data.
"""

from __future__ import annotations

import torch

NEG = -1.0e9  # "minus infinity" that stays finite (exp(NEG - max) == 0 in FP32)


def match_scores(desc_sat: torch.Tensor, desc_grd: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """Matching logits ``<d_s, d_g> / T``: ``[B, D, Ns]``, ``[B, D, Ng]`` -> ``[B, Ns, Ng]``."""
    if desc_sat.dim() != 3 or desc_grd.dim() != 3 or desc_sat.shape[:2] != desc_grd.shape[:2]:
        raise ValueError(
            f"match_scores: expected desc_sat [B, D, Ns] and desc_grd [B, D, Ng] with the same B, D; "
            f"got {tuple(desc_sat.shape)} and {tuple(desc_grd.shape)}"
        )
    return torch.einsum("bds,bdg->bsg", desc_sat, desc_grd) / temperature


def dual_softmax(
    logits: torch.Tensor,
    valid_sat: torch.Tensor,
    valid_grd: torch.Tensor,
    dustbin: torch.Tensor,
    dustbin_sat: torch.Tensor | None = None,
    dustbin_grd: torch.Tensor | None = None,
) -> torch.Tensor:
    """FG^2 dual softmax with one dustbin row and column: ``[B, Ns, Ng]`` -> ``P [B, Ns, Ng]``.

    The logits are augmented with a row and a column filled with the (learnable, scalar)
    ``dustbin`` logit; cells with ``valid_* == False`` are masked (their rows / columns of
    ``P`` are exactly 0); ``P = softmax over rows * softmax over columns`` of the augmented
    matrix, with the dustbin row and column dropped. The adaptive dustbin (ViewBridge):
    ``dustbin_sat [B, Ns]`` fills the dustbin column (one logit per satellite row) and
    ``dustbin_grd [B, Ng]`` the dustbin row; the corner keeps ``dustbin`` (it never reaches ``P``).
    """
    b, ns, ng = logits.shape
    db = torch.as_tensor(dustbin, dtype=logits.dtype, device=logits.device).reshape(1, 1, 1)
    col = db.expand(b, ns, 1) if dustbin_sat is None else dustbin_sat.reshape(b, ns, 1).to(logits.dtype)
    row = db.expand(b, 1, ng) if dustbin_grd is None else dustbin_grd.reshape(b, 1, ng).to(logits.dtype)
    aug = torch.cat([logits, col], dim=2)
    aug = torch.cat([aug, torch.cat([row, db.expand(b, 1, 1)], dim=2)], dim=1)  # [B, Ns + 1, Ng + 1]
    ones = torch.ones(b, 1, dtype=torch.bool, device=logits.device)
    row_ok = torch.cat([valid_sat.reshape(b, ns).bool(), ones], dim=1)
    col_ok = torch.cat([valid_grd.reshape(b, ng).bool(), ones], dim=1)
    mask = row_ok[:, :, None] & col_ok[:, None, :]
    aug = torch.where(mask, aug, torch.full_like(aug, NEG))
    p = torch.softmax(aug, dim=2) * torch.softmax(aug, dim=1)
    return p[:, :ns, :ng] * mask[:, :ns, :ng]


def inverse_prob(prob: torch.Tensor) -> torch.Tensor:
    """``1 / p`` where ``p > 0``, ``+inf`` elsewhere (precompute it to draw from ``p`` often)."""
    p = prob.detach()
    return torch.where(p > 0, 1.0 / p, torch.full_like(p, float("inf")))


Generators = torch.Generator | list[torch.Generator] | None


def per_sample(make, shape: tuple[int, ...], generator: Generators, where: str = "draw") -> torch.Tensor:
    """``make(shape, generator) -> tensor`` of ``shape [B, ...]`` from one generator (None: torch's),
    or, with one generator per sample (a list of ``B``), sample ``i``'s slice ``make(shape[1:],
    generator[i])``: its numbers then depend on its own generator and the per-sample shape only,
    not on its batch (its neighbours, its position, the batch size). One call per sample and per
    draw: the draws of a batch are a handful of such calls, the computation stays batched."""
    if not isinstance(generator, (list, tuple)):
        return make(tuple(shape), generator)
    if len(generator) != shape[0]:
        raise ValueError(f"{where}: {len(generator)} generators for a batch of {shape[0]}")
    if not generator:
        return make(tuple(shape), None)
    return torch.stack([make(tuple(shape[1:]), g) for g in generator])


def rand(shape: tuple[int, ...], generator: Generators = None, device=None) -> torch.Tensor:
    """``U[0, 1)`` float32 of ``shape [B, ...]`` (see :func:`per_sample`)."""
    return per_sample(lambda s, g: torch.rand(s, generator=g, device=device), shape, generator, "rand")


def randint(high: int, shape: tuple[int, ...], generator: Generators = None, device=None) -> torch.Tensor:
    """int64 uniform in ``[0, high)`` of ``shape [B, ...]`` (see :func:`per_sample`)."""
    return per_sample(lambda s, g: torch.randint(0, high, s, generator=g, device=device), shape, generator,
                      "randint")


def exponential(shape: tuple[int, ...], generator: Generators = None, device=None) -> torch.Tensor:
    """``Exp(1)`` float32 of ``shape [B, ...]`` (see :func:`per_sample`)."""
    return per_sample(lambda s, g: torch.empty(s, device=device).exponential_(generator=g), shape, generator,
                      "exponential")


def uniform_like(x: torch.Tensor, generator: Generators = None) -> torch.Tensor:
    """``U[0, 1)`` of ``x``'s shape ``[B, ...]``: from one generator (None: torch's), or from one
    generator per sample (a list of ``B``), so a sample's draws do not depend on its batch."""
    return per_sample(lambda s, g: torch.empty(s, dtype=x.dtype, device=x.device).uniform_(generator=g),
                      tuple(x.shape), generator, "uniform_like")


def select_generators(generator: Generators, rows: list[int]) -> Generators:
    """The generators of the samples ``rows`` (a single generator or None is shared)."""
    return [generator[i] for i in rows] if isinstance(generator, (list, tuple)) else generator


def gumbel_topk(
    prob: torch.Tensor, num: int, generator: Generators = None,
    inv_prob: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices ``[B, num]`` drawn without replacement from ``prob [B, M]`` (>= 0, any scale).

    Gumbel-top-k in the Efraimidis-Spirakis form: the ``num`` largest keys ``log(U) / p``
    (``U ~ U[0, 1)``; equivalently ``U^(1/p)``, or ``log p + Gumbel``) are a sample without
    replacement proportional to ``p``. Entries with ``p == 0`` get the key ``-inf`` and are only
    returned once every positive entry has been drawn. ``inv_prob`` (:func:`inverse_prob`)
    saves one pass when the same ``prob`` is sampled repeatedly (RANSAC rounds).
    """
    b, m = prob.shape
    if not 0 < num <= m:
        raise ValueError(f"cannot draw {num} entries without replacement from {m}")
    inv = inverse_prob(prob) if inv_prob is None else inv_prob
    keys = uniform_like(inv, generator).log_().mul_(inv)
    return keys.topk(num, dim=1, sorted=False).indices


def sample_correspondences(
    P: torch.Tensor, num: int = 1024, generator: Generators = None,
    inv_P: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draw ``num`` cell pairs without replacement with probability ``P [B, Ns, Ng]``.

    Returns ``idx_s [B, num]``, ``idx_g [B, num]`` (flat cell indices) and ``weight [B, num]``,
    the ``P`` value of each pair (differentiable w.r.t. ``P``). When a sample has fewer than
    ``num`` non-zero entries the remaining draws are arbitrary zero-probability pairs whose
    weight is exactly 0. ``inv_P``: :func:`inverse_prob` of ``P`` flattened to ``[B, Ns * Ng]``.
    """
    b, ns, ng = P.shape
    flat = P.reshape(b, ns * ng)
    idx = gumbel_topk(flat, num, generator, inv_P)
    weight = flat.gather(1, idx)
    return idx // ng, idx % ng, weight

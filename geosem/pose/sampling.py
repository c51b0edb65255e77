"""Drawing ``num`` of ``M`` entries without replacement proportionally to weights, many times.

RANSAC draws 8192 of the 1681 x 1681 = 2.8 M cells of ``P`` per round, 20 rounds per sample.
Two samplers with the same distribution (successive sampling without replacement, i.e. what
``torch.multinomial(p, num)`` and Gumbel-top-k draw):

- ``gumbel``: Efraimidis-Spirakis keys on every entry every round (:func:`gumbel_rounds`):
  ``M`` random numbers, a log and a top-k over ``M`` per round.
- ``head_tail`` (default): the same draw as an *exponential race*. Entry ``i`` "arrives" at
  time ``E_i / p_i`` (``E_i ~ Exp(1)``); the ``num`` first arrivals are the sample. The few
  entries that hold most of the mass (the *head*: the ``head_per_col`` largest entries of each
  column of ``P``) get their own clocks. The other entries (the *tail*) are simulated as one
  Poisson process of rate ``S_tail = sum(p_tail)`` whose events pick an entry proportionally to
  its weight (with replacement): the first event of entry ``i`` is then exactly its arrival
  ``Exp(p_i)``, independent of the others. ``C`` tail events are drawn per round: the
  ``(C+1)``-th event time ``h ~ Gamma(C + 1, S_tail)`` is the horizon, the ``C`` events before
  it are i.i.d. uniform in ``[0, h)``, so an entry picked ``n`` times first arrives at
  ``h (1 - (1 - U)^(1/n))``. The race is known exactly up to ``h``; when the ``num``-th
  arrival is before ``h`` the draw equals the full race, otherwise (a tail too concentrated
  for ``C`` events: rare, see the tests) that sample is redrawn with ``gumbel``
  (one host sync per call decides whether any sample needs it).

  Per round it costs ``C`` + head random numbers, a sort of ``C`` and ``C`` binary searches in
  an integer cumulative sum built once per sample, instead of ``M`` keys and a top-k over ``M``.
  The tail weights are quantised to multiples of ``2^-42 S_tail`` (integer cumulative sum,
  exact arithmetic); with the modulo that maps the few draws above the quantised total this
  moves the distribution by at most ``2 M 2^-42`` (1.3e-6 for 2.8 M entries) in total variation
  per draw, below the float32 rounding of ``P`` itself. A float32 cumulative sum over 2.8 M
  entries would not do: its rounding (1e-7 of the running total) exceeds most tail weights.
"""

from __future__ import annotations

import torch

SAMPLERS = ("head_tail", "gumbel")
_Q_BITS = 42  # tail weights as integer multiples of 2^-42 of the tail mass


def check_sampler(name: str) -> str:
    if name not in SAMPLERS:
        raise ValueError(f"unknown RANSAC sampler {name!r}; known: {', '.join(SAMPLERS)}")
    return name


def gumbel_rounds(prob: torch.Tensor, num: int, rounds: int, generator=None) -> torch.Tensor:
    """``[B, rounds, num]`` flat indices, each round an independent draw from ``prob [B, M]``."""
    from geosem.matching import gumbel_topk, inverse_prob

    inv = inverse_prob(prob)
    return torch.stack([gumbel_topk(prob, num, generator, inv) for _ in range(rounds)], dim=1)


def column_head(P: torch.Tensor, per_col: int) -> torch.Tensor:
    """Flat indices ``[B, per_col * Ng]``: the ``per_col`` largest entries per column of ``P [B, Ns, Ng]``."""
    b, ns, ng = P.shape
    k = min(per_col, ns)
    idx_s = P.topk(k, dim=1, sorted=False).indices  # [B, k, Ng]
    col = torch.arange(ng, device=P.device)
    return (idx_s * ng + col).reshape(b, k * ng)


def _run_lengths(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted ``labels [..., C]`` -> ``first [..., C]`` (first of its run), run length (valid at firsts)."""
    first = torch.ones_like(labels, dtype=torch.bool)
    first[..., 1:] = labels[..., 1:] != labels[..., :-1]
    pos = torch.arange(labels.shape[-1], device=labels.device).expand_as(labels)
    end = torch.searchsorted(labels, labels, right=True)  # one past the run's last element
    return first, end - pos


def _tail_cdf(tail: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer cumulative sum of ``tail [B, M]`` quantised to ``2^-42`` of its mass, and its total ``[B]``."""
    mass = tail.sum(1, keepdim=True)
    scale = torch.where(mass > 0, (2.0**_Q_BITS) / mass.clamp_min(1e-30), torch.zeros_like(mass))
    cdf = (tail * scale).long().cumsum(1)  # truncation = floor for weights >= 0
    return cdf, cdf[:, -1]


def _tail_arrivals(cdf, total, mass, rounds: int, draws: int, generator):
    """First arrivals of the tail's Poisson events: ``time, label [B, R, C]``, horizon ``[B, R]``."""
    from geosem.matching import exponential, rand, randint

    b = cdf.shape[0]
    dev = cdf.device
    r = randint(2**_Q_BITS, (b, rounds * draws), generator, dev)
    r = (r % total.clamp_min(1)[:, None]).reshape(b, rounds, draws).sort(-1).values
    labels = torch.searchsorted(cdf, r.reshape(b, -1), right=True).reshape(b, rounds, draws)
    labels = labels.clamp_max(cdf.shape[1] - 1)
    first, n = _run_lengths(labels)
    exp = exponential((b, rounds, draws + 1), generator, dev)
    has_tail = (total > 0)[:, None]
    horizon = torch.where(has_tail, exp.sum(-1) / mass.clamp_min(1e-30)[:, None],
                          torch.full((b, rounds), float("inf"), device=dev))
    u = rand((b, rounds, draws), generator, dev)
    frac = -torch.expm1(torch.log1p(-u) / n.clamp_min(1).float())  # min of n uniforms
    time = torch.where(first & has_tail[..., None], horizon[..., None] * frac,
                       torch.full_like(frac, float("inf")))
    return time, labels, horizon


def head_tail_rounds(
    prob: torch.Tensor, head: torch.Tensor, num: int, rounds: int, tail_draws: int, generator=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, rounds, num]`` flat indices drawn from ``prob [B, M]`` with head entries ``head [B, Nh]``.

    Returns the indices and ``ok [B]``: False where some round's race was not resolved within
    its ``tail_draws`` tail events (the caller redraws those samples).
    """
    from geosem.matching import exponential

    b, m = prob.shape
    p_head = prob.gather(1, head)
    tail = prob.scatter(1, head, torch.zeros_like(p_head))
    cdf, total = _tail_cdf(tail)
    t_tail, lab_tail, horizon = _tail_arrivals(cdf, total, tail.sum(1), rounds, tail_draws, generator)
    e = exponential((b, rounds, head.shape[1]), generator, prob.device)
    pos_head = (p_head > 0)[:, None, :]
    t_head = torch.where(pos_head, e / p_head.clamp_min(1e-38)[:, None, :], torch.full_like(e, float("inf")))
    times = torch.cat([t_head, t_tail], dim=-1)
    labels = torch.cat([head[:, None, :].expand(-1, rounds, -1), lab_tail], dim=-1)
    t_sel, pos = times.topk(num, dim=-1, largest=False, sorted=False)
    last = t_sel.max(-1).values
    ok = last < horizon  # horizon is +inf without a tail: then every finite draw is resolved
    return labels.gather(-1, pos), ok.all(-1)


def draw_rounds(
    P: torch.Tensor, num: int, rounds: int, generator=None, sampler: str = "head_tail",
    head_per_col: int = 4, tail_draws: int = 0,
) -> torch.Tensor:
    """``[B, rounds, num]`` flat cell indices into ``P [B, Ns, Ng]``, each round a draw without replacement.

    ``tail_draws``: tail events per round for ``head_tail`` (0: ``num``). ``generator``: one
    generator, or one per sample (a list of ``B``: a sample's draw then does not depend on its
    batch, :func:`geosem.matching.per_sample`).
    """
    from geosem.matching import select_generators

    check_sampler(sampler)
    b, ns, ng = P.shape
    flat = P.reshape(b, ns * ng)
    if sampler == "gumbel" or num >= flat.shape[1]:
        return gumbel_rounds(flat, num, rounds, generator)
    head = column_head(P, head_per_col)
    idx, ok = head_tail_rounds(flat, head, num, rounds, tail_draws or num, generator)
    if not bool(ok.all()):  # the one host sync: a rare redraw of unresolved samples
        bad = (~ok).nonzero()[:, 0]
        idx[bad] = gumbel_rounds(flat[bad], num, rounds, select_generators(generator, bad.tolist()))
    return idx

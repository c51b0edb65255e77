"""Global-batch statistics of the objective and per-sample random draws (docs/training.md).

**Pooled ratios.** Several terms are a ratio ``sum_n x_n / sum_n c_n`` pooled over the batch
(the paper's sets ``Omega``, ``V_v``, ``A`` are sets of cells of the whole batch). On ``W``
processes each one holds a shard of the batch and DDP *averages* the gradients, so a process
returns ``W * sum_local(x) / sum_global(c)``: the denominator is all-reduced (summed over the
processes, no gradient), and the average of the ``W`` gradients is exactly the gradient of the
global ratio, up to the order of the float reductions. The denominators are counts, target
masses or weights that carry no gradient (they are detached here in any case).

The trainer opens :func:`global_batch` around the loss with the number of processes; outside it
(evaluation, tests, one process) the statistics are those of the local batch. Every ratio does
one all-reduce, in the same order on every process (the objective has no data-dependent branch
around a ratio), so the collectives always match.

**Per-sample draws.** :func:`sample_generators` gives one ``torch.Generator`` per sample seeded
from ``(run seed, global step, dataset index)``, so a sample's correspondence draws do not
depend on which process holds it nor on its position in the batch. The model's own random ops
(FG^2's attention dropout, :class:`geosem.models.cross_attention.SampleDropout`) draw the same
way inside :func:`sample_draws`, which the trainer opens around the forward: the ``k``-th random
op of a forward draws sample ``b``'s mask from a generator seeded with ``(seed_b, k)``.
"""

from __future__ import annotations

import contextlib
import contextvars
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class GlobalBatch:
    """The processes sharing one optimizer step's batch (``world`` = 1: the local batch)."""

    world: int = 1

    def total(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` (detached, float) summed over the processes."""
        x = x.detach().float().clone()
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(x)
        return x


LOCAL = GlobalBatch(1)
_CURRENT: contextvars.ContextVar[GlobalBatch | None] = contextvars.ContextVar("geosem_batch", default=None)


def current() -> GlobalBatch:
    return _CURRENT.get() or LOCAL


@contextlib.contextmanager
def global_batch(world: int):
    """Pool the objective's ratios over ``world`` processes (each must run the same loss calls)."""
    if world < 1:
        raise ValueError(f"global_batch: world must be >= 1, got {world}")
    token = _CURRENT.set(GlobalBatch(int(world)))
    try:
        yield
    finally:
        _CURRENT.reset(token)


def pooled_ratio(num: torch.Tensor, den: torch.Tensor, floor: float = 1.0) -> torch.Tensor:
    """``W * num / max(sum_processes(den), floor)``: this process's share of a global ratio."""
    gb = current()
    return gb.world * num / gb.total(den).clamp_min(floor)


def sample_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean of the per-sample values ``x [B]`` over the global batch: a pooled ratio whose count
    is the number of samples, so shards of different sizes weigh each sample the same."""
    return pooled_ratio(x.sum(), torch.tensor(float(x.shape[0]), device=x.device))


def summed(x: torch.Tensor) -> torch.Tensor:
    """``x`` summed over the processes **with** its gradient (a differentiable all-reduce, as
    ``GlobalBatchNorm2d``'s): for statistics of the global batch that the loss differentiates
    through (DenseFlow's standardised errors). The local ``x`` outside :func:`global_batch`."""
    if current().world == 1:
        return x
    from geosem.models.batchnorm import _all_reduce

    return _all_reduce(x.contiguous())


def pooled_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the global batch's ``mask`` (0 when empty; masked entries may be non-finite)."""
    m = mask.bool()
    return pooled_ratio(torch.where(m, x, torch.zeros_like(x)).sum(), m.sum())


_DRAWS: contextvars.ContextVar[list | None] = contextvars.ContextVar("geosem_draws", default=None)


@contextlib.contextmanager
def sample_draws(seeds: torch.Tensor):
    """Per-sample seeds ``[B]`` (int64) for the random ops of a model forward (see the module docstring)."""
    token = _DRAWS.set([[int(s) for s in seeds.reshape(-1).tolist()], 0])
    try:
        yield
    finally:
        _DRAWS.reset(token)


def _mix(seed: int, k: int) -> int:
    """splitmix64 of ``seed`` and the op counter ``k`` (a stream apart from the loss's draws)."""
    z = (seed + (k + 1) * 0x9E3779B97F4A7C15 + 0xD0D0) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return (z ^ (z >> 31)) & 0x7FFFFFFFFFFFFFFF


def op_generators(batch: int, device) -> list[torch.Generator] | None:
    """One generator per sample for the next random op of the forward; None outside
    :func:`sample_draws` (the op then uses torch's global generator)."""
    state = _DRAWS.get()
    if state is None:
        return None
    seeds, k = state
    if len(seeds) != batch:
        raise ValueError(f"a random op of the forward got a batch of {batch} samples, but sample_draws holds "
                         f"{len(seeds)} seeds (one per sample of the batch)")
    state[1] = k + 1
    return sample_generators(torch.tensor([_mix(s, k) for s in seeds], dtype=torch.int64), device)


def sample_generators(seeds: torch.Tensor, device) -> list[torch.Generator]:
    """One generator per sample on ``device``, seeded with ``seeds [B]`` (int64)."""
    out = []
    for s in seeds.reshape(-1).tolist():
        g = torch.Generator(device=device)
        g.manual_seed(int(s) & 0x7FFFFFFFFFFFFFFF)
        out.append(g)
    return out

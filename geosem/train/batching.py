"""Global-batch decomposition and the samplers that shard data over processes.

A training step consumes exactly ``global_batch`` samples ``G`` on any number of processes
``W <= G``: ``accumulation`` micro-steps ``A`` of ``M = G / A`` samples each, and micro-step
``M`` split over the processes as evenly as it goes, so the shards may differ by one sample
(24 on 16 processes: 8 processes of 2 and 8 of 1; 24 on 5: 5, 5, 5, 5, 4). Process ``r`` holds
``M // W + (r < M % W)`` samples of every micro-step (:meth:`BatchPlan.shard`).
``train.per_device_batch`` (``p > 0``) caps a process's micro-batch: ``A`` is the fewest
micro-steps with ``G % A == 0``, ``M >= W`` and every shard ``<= p``; ``p = 0``: ``A = 1``.

The epoch order is a seeded permutation of the dataset (``seed``, ``epoch``); optimizer step
``s`` takes the slice ``[s G, (s + 1) G)`` of it, micro-step ``a`` its ``[a M, (a + 1) M)``
part, and process ``r`` the chunk of that part starting at the sum of the shards of processes
``< r``. Every process sees disjoint samples and the union of one step's micro-batches does not
depend on how the global batch is decomposed. The incomplete last global batch of an epoch is
dropped. The data position of a run is therefore just ``(epoch, step within epoch)``.

The gradient of an uneven split is still the one-process gradient of the global batch: every
loss term is a ratio pooled over the processes (:mod:`geosem.losses.reduce`: each process
returns ``W x sum_local / sum_global``, and DDP's mean over ``W`` gives the global ratio
whatever the shard sizes).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BatchPlan:
    global_batch: int
    per_device: int  # the largest shard of a micro-step (the first processes' one)
    processes: int
    accumulation: int

    @property
    def micro_batch(self) -> int:
        """Samples of one micro-step over all processes, ``M = G / A``."""
        return self.global_batch // self.accumulation

    def shard(self, rank: int) -> int:
        """Samples process ``rank`` holds in every micro-step."""
        m, w = self.micro_batch, self.processes
        return m // w + (rank < m % w)

    def offset(self, rank: int) -> int:
        """Where process ``rank``'s shard starts in a micro-step's ``M`` samples."""
        m, w = self.micro_batch, self.processes
        return rank * (m // w) + min(rank, m % w)

    @property
    def uneven(self) -> bool:
        return self.micro_batch % self.processes != 0

    def describe(self) -> str:
        m, w = self.micro_batch, self.processes
        if self.uneven:
            big, small = m % w, w - m % w
            per = f"{self.per_device} per device on {big} and {self.per_device - 1} on {small} of the"
        else:
            per = f"{self.per_device} per device x"
        return (f"global batch {self.global_batch} = {per} {w} process(es) x {self.accumulation} "
                f"accumulation step(s)")


def _accumulation(global_batch: int, per_device_batch: int, processes: int) -> int | None:
    """The fewest micro-steps that fit the cap, or None (see the module docstring)."""
    if per_device_batch == 0:
        return 1
    for a in range(1, global_batch + 1):
        m = global_batch // a
        if global_batch % a == 0 and m >= processes and -(-m // processes) <= per_device_batch:
            return a
    return None


def valid_per_device(global_batch: int, processes: int) -> list[int]:
    """The ``train.per_device_batch`` values > 0 that split ``global_batch`` over ``processes``."""
    return [p for p in range(1, global_batch + 1) if _accumulation(global_batch, p, processes)]


def _ranges(values: list[int]) -> str:
    out, i = [], 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        out.append(str(values[i]) if i == j else f"{values[i]}..{values[j]}")
        i = j + 1
    return ", ".join(out)


def check_world_size(global_batch: int, processes: int) -> None:
    """ValueError listing the valid choices when ``processes`` cannot each get a sample."""
    if processes > global_batch:
        multiples = ", ".join(str(processes * k) for k in (1, 2, 3))
        raise ValueError(
            f"train.global_batch={global_batch} cannot be split over {processes} processes: every process "
            f"needs at least one sample of each step; run on at most {global_batch} processes "
            f"(1..{global_batch}), "
            f"or set train.global_batch to at least {processes} (e.g. {multiples}; the paper's is 24)")


def resolve_batch(global_batch: int, per_device_batch: int, processes: int) -> BatchPlan:
    """The decomposition of ``global_batch`` over ``processes`` (see the module docstring); a
    ValueError naming the numbers and listing the valid choices when there is none."""
    if global_batch < 1 or processes < 1 or per_device_batch < 0:
        raise ValueError(f"train.global_batch={global_batch} and the {processes} process(es) must be >= 1 "
                         f"and train.per_device_batch={per_device_batch} >= 0")
    check_world_size(global_batch, processes)
    a = _accumulation(global_batch, per_device_batch, processes)
    if a is None:
        raise ValueError(
            f"train.per_device_batch={per_device_batch} cannot split train.global_batch={global_batch} over "
            f"{processes} processes into equal micro-steps; valid: 0 (automatic, no accumulation) or "
            f"{_ranges(valid_per_device(global_batch, processes))}")
    m = global_batch // a
    return BatchPlan(global_batch, -(-m // processes), processes, a)


def epoch_permutation(n: int, seed: int, epoch: int) -> torch.Tensor:
    g = torch.Generator()
    g.manual_seed(int(seed) * 1_000_003 + int(epoch))
    return torch.randperm(n, generator=g)


class TrainSampler(torch.utils.data.Sampler):
    """This process's indices of one epoch, from optimizer step ``start_step`` on."""

    def __init__(self, n: int, plan: BatchPlan, rank: int, seed: int):
        if n < plan.global_batch:
            raise ValueError(f"the training split has {n} samples, fewer than one global batch "
                             f"(train.global_batch={plan.global_batch})")
        self.n, self.plan, self.rank, self.seed = n, plan, rank, seed
        self.epoch, self.start_step = 0, 0

    @property
    def steps_per_epoch(self) -> int:
        return self.n // self.plan.global_batch

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        self.epoch, self.start_step = epoch, start_step

    def step_indices(self, perm: torch.Tensor, step: int) -> list[int]:
        plan = self.plan
        n, start = plan.shard(self.rank), plan.offset(self.rank)
        out: list[int] = []
        for a in range(plan.accumulation):
            lo = step * plan.global_batch + a * plan.micro_batch + start
            out += perm[lo:lo + n].tolist()
        return out

    def __iter__(self):
        perm = epoch_permutation(self.n, self.seed, self.epoch)
        for step in range(self.start_step, self.steps_per_epoch):
            yield from self.step_indices(perm, step)

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.start_step) * self.plan.shard(self.rank) * self.plan.accumulation


class EvalSampler(torch.utils.data.Sampler):
    """Indices ``rank, rank + W, ...``, padded by repeating the first ones so every process runs
    the same number of batches; the padding is removed after the gather (by dataset index)."""

    def __init__(self, n: int, processes: int, rank: int):
        self.n, self.w, self.rank = n, processes, rank
        self.per_rank = -(-n // processes) if n else 0

    def __iter__(self):
        for k in range(self.per_rank):
            yield (self.rank + k * self.w) % self.n

    def __len__(self) -> int:
        return self.per_rank

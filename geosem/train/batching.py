"""Global-batch decomposition and the samplers that shard data over processes.

A training step consumes exactly ``global_batch`` samples: ``per_device x processes x
accumulation``. The epoch order is a seeded permutation of the dataset (``seed``, ``epoch``);
optimizer step ``s`` takes the slice ``[s G, (s + 1) G)`` of it and micro-step ``a`` of process
``r`` takes the ``(a W + r)``-th chunk of ``per_device`` samples of that slice, so every process
sees disjoint samples and the union of one step's micro-batches does not depend on how the
global batch is decomposed. The incomplete last global batch of an epoch is dropped. The data
position of a run is therefore just ``(epoch, step within epoch)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BatchPlan:
    global_batch: int
    per_device: int
    processes: int
    accumulation: int

    def describe(self) -> str:
        return (f"global batch {self.global_batch} = {self.per_device} per device x {self.processes} "
                f"process(es) x {self.accumulation} accumulation step(s)")


def resolve_batch(global_batch: int, per_device_batch: int, processes: int) -> BatchPlan:
    """Derive the accumulation steps; raise ValueError naming the numbers when they do not divide."""
    if global_batch < 1 or processes < 1 or per_device_batch < 0:
        raise ValueError(f"train.global_batch={global_batch} and the {processes} process(es) must be >= 1 "
                         f"and train.per_device_batch={per_device_batch} >= 0")
    if per_device_batch == 0:
        if global_batch % processes:
            raise ValueError(
                f"train.global_batch={global_batch} is not divisible by the {processes} processes; "
                f"set train.per_device_batch so that per_device_batch x {processes} x accumulation = "
                f"{global_batch}, or change the number of processes")
        per_device_batch = global_batch // processes
    per_step = per_device_batch * processes
    if global_batch % per_step:
        raise ValueError(
            f"train.global_batch={global_batch} is not a multiple of train.per_device_batch="
            f"{per_device_batch} x {processes} processes = {per_step}; choose per_device_batch so that "
            f"per_device_batch x processes x accumulation = global_batch")
    return BatchPlan(global_batch, per_device_batch, processes, global_batch // per_step)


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
        p, w, g = self.plan.per_device, self.plan.processes, self.plan.global_batch
        out: list[int] = []
        for a in range(self.plan.accumulation):
            lo = step * g + (a * w + self.rank) * p
            out += perm[lo:lo + p].tolist()
        return out

    def __iter__(self):
        perm = epoch_permutation(self.n, self.seed, self.epoch)
        for step in range(self.start_step, self.steps_per_epoch):
            yield from self.step_indices(perm, step)

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.start_step) * self.plan.per_device * self.plan.accumulation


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

"""Build the pieces of a run from a config: accelerator, model, data, optimizer, scheduler.

``model.backend=toy`` / ``data.dataset=toy`` select the test doubles of :mod:`geosem.train.toy`;
everything else goes to the real registries (``geosem.models.build_model``,
``geosem.data.build_dataset``).
"""

from __future__ import annotations

import logging
import math

import torch

from geosem.train.batching import BatchPlan, EvalSampler, TrainSampler


def bind_run_device(cfg, log: logging.Logger | None = None):
    """Resolve ``run.device`` before accelerate exists (:func:`devices.bind_device`) and log the choice.

    Raises DeviceUnavailable when an explicit backend cannot be used.
    """
    from devices import bind_device, describe_choice

    dev = bind_device(str(cfg.run.device))
    (log or logging.getLogger("geosem.train")).info("%s", describe_choice(dev))
    init_process_state(cfg, dev)
    return dev


DIST_TIMEOUT_S = {"cpu": 300.0}  # run.dist_timeout_s=0 on this device type; others: torch's 1800 s


def dist_timeout_s(cfg, dev) -> float:
    """``run.dist_timeout_s``, or its default for ``dev`` (300 s on CPU / gloo, 1800 s elsewhere)."""
    t = float(getattr(cfg.run, "dist_timeout_s", 0.0) or 0.0)
    if t < 0:
        raise ValueError(f"run.dist_timeout_s={t}: expected a number of seconds > 0 (0: the default)")
    return t or DIST_TIMEOUT_S.get(dev.type, 1800.0)


def init_process_state(cfg, dev) -> None:
    """accelerate's process state, made first here so that its process group (a multi-process
    launch) gets the ``run.dist_timeout_s`` timeout: a peer that hangs (SIGSTOP, a stuck device)
    then ends the collective of every rank waiting on it with an error instead of gloo's /
    NCCL's 30 minutes. Later ``PartialState()`` / ``Accelerator()`` calls reuse this state."""
    import datetime

    from accelerate import PartialState

    from devices import accelerate_cpu_flag, dist_env

    if dist_env().world_size <= 1:
        return
    PartialState(cpu=accelerate_cpu_flag(dev), timeout=datetime.timedelta(seconds=dist_timeout_s(cfg, dev)))


def make_accelerator(dev, **kwargs):
    """``accelerate.Accelerator`` on the bound device ``dev``; DeviceUnavailable when it came up elsewhere."""
    from accelerate import Accelerator

    from devices import accelerate_cpu_flag, check_bound_device

    acc = Accelerator(cpu=accelerate_cpu_flag(dev), **kwargs)
    check_bound_device(dev, acc.device)
    return acc


def build_model(cfg) -> torch.nn.Module:
    if cfg.model.backend == "toy":
        from geosem.train.toy import ToyModel

        return ToyModel(cfg)
    from geosem.models.build import build_model as real_build

    return real_build(cfg)


def required_targets(cfg) -> set[str]:
    from geosem.losses.objective import required_targets as req

    return req(cfg)


def build_dataset(cfg, split: str):
    if cfg.data.dataset == "toy":
        from geosem.train.toy import ToyDataset

        return ToyDataset(split, seed=cfg.data.val_seed)
    from geosem.data.build import build_dataset as real_build

    return real_build(cfg.data, split, model_cfg=cfg.model, need_targets=required_targets(cfg))


def collate_fn(cfg):
    from geosem.data.sample import collate

    return collate


def mix_seed(*parts: int) -> int:
    h = 0x9E3779B97F4A7C15
    for p in parts:
        h = (h ^ (int(p) + 0x632BE59BD9B4E019 + (h << 6) + (h >> 2))) & 0xFFFFFFFFFFFFFFFF
    return h & 0x7FFFFFFFFFFFFFFF


class EpochSeeded(torch.utils.data.Dataset):
    """Loads sample ``i`` of epoch ``e`` under torch's RNG seeded with ``(seed, e, i)``.

    A training sample's augmentation then depends on nothing but ``(seed, epoch, index)``: not
    on the worker that loads it nor on the process count, so a resumed run and a run on any
    number of processes see exactly the same samples. The caller's RNG state is restored.
    The sample also carries ``_index`` (its dataset index), from which the trainer keys the
    loss's random draws (:func:`draw_seeds`).
    """

    def __init__(self, dataset, seed: int):
        self.dataset, self.seed, self.epoch = dataset, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(mix_seed(self.seed, self.epoch, i))
            item = self.dataset[i]
        return {**item, "_index": torch.tensor(i)} if isinstance(item, dict) else item


def draw_seeds(seed: int, step: int, index: torch.Tensor) -> torch.Tensor:
    """``[B]`` int64 seeds of the loss's per-sample draws: ``mix_seed(run seed, step, dataset index)``."""
    return torch.tensor([mix_seed(seed, step, i) for i in index.reshape(-1).tolist()], dtype=torch.int64)


def worker_init(worker_id: int) -> None:
    """DataLoader workers ignore SIGINT / SIGTERM (the main process saves and stops them)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    from geosem.data.io import worker_init as data_worker_init

    data_worker_init(worker_id)


def _worker_init(workers: int):
    """``worker_init_fn`` for ``workers`` DataLoader workers (None without workers); makes the
    parent fork-safe for OpenCV first (:func:`geosem.data.io.before_fork`)."""
    if not workers:
        return None
    from geosem.data.io import before_fork

    before_fork(workers)
    return worker_init


def train_loader(cfg, dataset: EpochSeeded, plan: BatchPlan, rank: int) -> torch.utils.data.DataLoader:
    """The training loader, with its own generator (see :func:`seed_train_loader`)."""
    sampler = TrainSampler(len(dataset), plan, rank, cfg.run.seed)
    workers = int(cfg.data.num_workers)
    return torch.utils.data.DataLoader(
        dataset, batch_size=plan.per_device, sampler=sampler, collate_fn=collate_fn(cfg),
        num_workers=workers, worker_init_fn=_worker_init(workers),
        persistent_workers=False, drop_last=False, generator=torch.Generator())


def seed_train_loader(loader: torch.utils.data.DataLoader, seed: int, rank: int, epoch: int) -> None:
    """Seed the loader's own generator from ``(seed, rank, epoch)`` before each ``iter(loader)``.

    Every ``iter()`` draws the workers' base seed from ``loader.generator`` (torch's *global*
    generator when there is none). With its own generator the loader never moves the global
    generator that the loss samples from, so a resume in the middle of an epoch (which makes
    one more ``iter()`` than the uninterrupted run) stays bit-identical; seeding it from the
    epoch (which the checkpoint holds) also gives the workers of a resumed epoch the same base
    seed as the uninterrupted run's.
    """
    loader.generator.manual_seed(mix_seed(seed, rank, epoch, 0x10AD))


def eval_loader(cfg, dataset, processes: int, rank: int, batch_size: int) -> torch.utils.data.DataLoader:
    sampler = EvalSampler(len(dataset), processes, rank)
    indexed = Indexed(dataset)
    workers = int(cfg.data.num_workers)
    generator = torch.Generator()  # iter() draws from it, not from torch's global generator
    generator.manual_seed(mix_seed(cfg.eval.seed, rank))
    return torch.utils.data.DataLoader(
        indexed, batch_size=batch_size, sampler=sampler, collate_fn=collate_fn(cfg),
        num_workers=workers, worker_init_fn=_worker_init(workers), generator=generator)


class Indexed(torch.utils.data.Dataset):
    """Adds ``_index`` (the dataset index) to every sample, for the de-duplicating gather."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        item = dict(self.dataset[i])
        item["_index"] = torch.tensor(i)
        return item


def build_optimizer(cfg, model: torch.nn.Module) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    betas = tuple(float(b) for b in cfg.train.betas)
    return torch.optim.Adam(params, lr=cfg.train.lr, betas=betas, weight_decay=cfg.train.weight_decay)


def build_scheduler(cfg, optimizer, total_steps: int):
    kind, warm = cfg.train.lr_schedule, int(cfg.train.warmup_steps)
    if kind not in ("constant", "cosine"):
        raise ValueError(f"train.lr_schedule={kind!r}; expected constant | cosine")

    def factor(step: int) -> float:
        if warm > 0 and step < warm:
            return (step + 1) / warm
        if kind == "constant":
            return 1.0
        progress = min(1.0, (step - warm) / max(1, total_steps - warm))
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)

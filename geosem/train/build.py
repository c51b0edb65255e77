"""Build the pieces of a run from a config: accelerator, model, data, optimizer, scheduler.

``model.backend=toy`` / ``data.dataset=toy`` select the test doubles of :mod:`geosem.train.toy`;
everything else goes to the real registries (``geosem.models.build_model``,
``geosem.data.build_dataset``).
"""

from __future__ import annotations

import logging
import math
import os
import sys

import torch

from geosem.train.batching import BatchPlan, EvalSampler, TrainSampler


def bind_run_device(cfg, log: logging.Logger | None = None):
    """Resolve ``run.device`` before accelerate exists (:func:`devices.bind_device`) and log the choice.

    Raises DeviceUnavailable when an explicit backend cannot be used.
    """
    from devices import bind_device, describe_choice

    log = log or logging.getLogger("geosem.train")
    apply_threads(cfg, log)
    dev = bind_device(str(cfg.run.device))
    log.info("%s", describe_choice(dev))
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
    process_state(dev, cfg)


def start_processes(cfg, log: logging.Logger | None = None, quiet: bool = False):
    """Deterministic mode (before the process group: HCCL reads it then), the bound device and
    accelerate's process group; ``(device, processes)``. Safe to call again (the trainer does)."""
    import torch.distributed as dist

    from devices import bind_device, set_deterministic

    if cfg.run.deterministic and not (dist.is_available() and dist.is_initialized()):
        set_deterministic(True)
    dev = bind_device(str(cfg.run.device)) if quiet else bind_run_device(cfg, log)
    return dev, process_state(dev, cfg).num_processes


def apply_threads(cfg, log: logging.Logger | None = None) -> None:
    """``run.threads > 0``: set torch's intra-op CPU threads (the thread count changes the float
    reduction order, so it is part of the machine fingerprint, devices/fingerprint.py)."""
    n = int(cfg.run.get("threads", 0) or 0)  # a partial config (geosem doctor) has none
    if n < 0:
        raise ValueError(f"run.threads={n}: expected 0 (torch's default) or a positive thread count")
    if n and torch.get_num_threads() != n:
        torch.set_num_threads(n)
        (log or logging.getLogger("geosem.train")).info("run.threads=%d: torch intra-op threads set", n)


class EngineError(RuntimeError):
    """The engine asked for (DeepSpeed) cannot engage here; the message says why. Never a fallback."""


DEEPSPEED_MIN, DEEPSPEED_BELOW = "0.20.3", "0.21"  # the tested range (the Makefile installs it)


def deepspeed_requested() -> bool:
    """Does the launcher ask for DeepSpeed (``accelerate launch`` with a DeepSpeed config sets
    ``ACCELERATE_USE_DEEPSPEED=true``; ``launch/launch.sh deepspeed`` does so)?"""
    return os.environ.get("ACCELERATE_USE_DEEPSPEED", "false").strip().lower() in ("1", "true", "yes")


def check_deepspeed(dev) -> None:
    """Make DeepSpeed engage on ``dev`` or raise :class:`EngineError` naming why it cannot.

    Checks that deepspeed is installed in the tested version range, that a launcher started
    this process (``LOCAL_RANK``), and points DeepSpeed's accelerator at the bound device type
    (``DS_ACCELERATOR``; a different value set by the user is refused, not overridden). Imports
    nothing from deepspeed.
    """
    import importlib.metadata
    import importlib.util

    why = "ACCELERATE_USE_DEEPSPEED=true asks for DeepSpeed, but"
    if importlib.util.find_spec("deepspeed") is None:
        raise EngineError(f"{why} deepspeed is not installed: pip install --no-build-isolation "
                          f"'deepspeed>={DEEPSPEED_MIN},<{DEEPSPEED_BELOW}' (or launch without DeepSpeed)")
    version = importlib.metadata.version("deepspeed")
    if not _version_in(version, DEEPSPEED_MIN, DEEPSPEED_BELOW):
        raise EngineError(f"{why} deepspeed {version} is installed; geosem needs >={DEEPSPEED_MIN},"
                          f"<{DEEPSPEED_BELOW} (ZeRO-2 bad-step skipping from the engine's gradient norm, "
                          f"FP32 gradient communication)")
    if "LOCAL_RANK" not in os.environ:
        raise EngineError(f"{why} this process was not started by a launcher (LOCAL_RANK is unset): use "
                          f"launch/launch.sh deepspeed CONFIG or accelerate launch --config_file "
                          f"launch/accelerate_deepspeed_zero2.yaml")
    want = {"cpu": "cpu", "cuda": "cuda", "npu": "npu"}.get(dev.type)
    if want is None:
        raise EngineError(f"{why} DeepSpeed has no accelerator for device type {dev.type!r}")
    have = os.environ.get("DS_ACCELERATOR")
    if have and have != want:
        raise EngineError(f"{why} DS_ACCELERATOR={have} while run.device resolved to {dev.device}; unset "
                          f"DS_ACCELERATOR or set it to {want}")
    os.environ["DS_ACCELERATOR"] = want


def _version_in(version: str, low: str, below: str) -> bool:
    def key(v: str) -> tuple[int, ...]:
        out = []
        for part in v.split("+")[0].split(".")[:3]:
            digits = "".join(ch for ch in part if ch.isdigit())
            out.append(int(digits or 0))
        return tuple(out + [0] * (3 - len(out)))

    return key(low) <= key(version) < key(below)


def _state_kwargs(dev) -> dict:
    """``cpu=`` / process-group arguments of accelerate's state for ``dev`` and the asked-for engine.

    Under DeepSpeed accelerate must not get ``cpu=True`` (it would run plain DDP, issue 27); on a
    CPU the process group is gloo (accelerate finds no accelerator backend by itself there).
    """
    from devices import accelerate_cpu_flag

    if not deepspeed_requested():
        return {"cpu": accelerate_cpu_flag(dev)}
    check_deepspeed(dev)
    return {"cpu": False, "backend": "gloo"} if dev.type == "cpu" else {"cpu": False}


def process_state(dev, cfg=None):
    """accelerate's ``PartialState`` (the process group) for ``dev`` and the asked-for engine;
    with ``cfg``, a multi-process group gets the ``run.dist_timeout_s`` timeout (the first call
    makes the group: later ``PartialState()`` / ``Accelerator()`` calls reuse it)."""
    import datetime

    from accelerate import PartialState

    from devices import dist_env

    kwargs = _state_kwargs(dev)  # checks DeepSpeed (and sets DS_ACCELERATOR) before it is imported
    if cfg is not None and dist_env().world_size > 1:
        kwargs["timeout"] = datetime.timedelta(seconds=dist_timeout_s(cfg, dev))
    if deepspeed_requested() and dev.type == "cpu":
        _no_shm_op()
    return PartialState(**kwargs)


def _no_shm_op() -> None:
    """On a CPU, DeepSpeed JIT-compiles a shared-memory all-reduce when its comm layer starts
    (a minute of g++ in every fresh environment, and a stale lock if killed); gloo does the
    collectives instead."""
    import importlib

    importlib.import_module("deepspeed.comm.torch").build_shm_op = lambda: None


def make_accelerator(dev, allow_deepspeed: bool = False, **kwargs):
    """``accelerate.Accelerator`` on the bound device ``dev``; DeviceUnavailable when it came up elsewhere.

    DeepSpeed engages when the launcher asks for it (:func:`deepspeed_requested`) and the caller
    can run under it (``allow_deepspeed``: training); otherwise, and whenever it cannot engage,
    an :class:`EngineError` says why. Nothing falls back silently to plain DDP.
    """
    from accelerate import Accelerator

    from devices import check_bound_device

    requested = deepspeed_requested()
    if requested and not allow_deepspeed:
        raise EngineError("ACCELERATE_USE_DEEPSPEED=true asks for DeepSpeed, which only `geosem train` "
                          "runs under; run this command without the DeepSpeed launcher (unset "
                          "ACCELERATE_USE_DEEPSPEED)")
    cpu = _state_kwargs(dev)["cpu"]
    process_state(dev)  # the process group first (on gloo for DeepSpeed on a CPU)
    acc = Accelerator(cpu=cpu, **kwargs)
    check_bound_device(dev, acc.device)
    if requested and str(acc.distributed_type) != "DistributedType.DEEPSPEED":
        raise EngineError(f"ACCELERATE_USE_DEEPSPEED=true asks for DeepSpeed, but accelerate came up as "
                          f"{acc.distributed_type} (an accelerate state made earlier in this process without "
                          f"DeepSpeed?)")
    return acc


def unwrap_model(acc, model: torch.nn.Module) -> torch.nn.Module:
    """``acc.unwrap_model(model)`` without importing deepspeed when nobody asked for it.

    accelerate's unwrap imports deepspeed whenever it is installed (to test for its engine class),
    which prints DeepSpeed's accelerator warning in every process (issue 26). Without DeepSpeed
    the wrappers are DDP / DataParallel (and ``torch.compile``'s ``_orig_mod``).
    """
    if "deepspeed" in sys.modules:
        return acc.unwrap_model(model)
    m = model
    while True:
        if isinstance(m, (torch.nn.parallel.DistributedDataParallel, torch.nn.DataParallel)):
            m = m.module
        elif "_orig_mod" in m.__dict__.get("_modules", {}):
            m = m._orig_mod
        else:
            return m


def deepspeed_stage(acc) -> int | None:
    """The ZeRO stage of ``acc``'s DeepSpeed plugin, None when DeepSpeed is not engaged."""
    if str(getattr(acc, "distributed_type", "")) != "DistributedType.DEEPSPEED":
        return None
    plugin = acc.state.deepspeed_plugin
    return int(plugin.deepspeed_config.get("zero_optimization", {}).get("stage", plugin.zero_stage or 0))


def engine_description(accelerator) -> dict:
    """What runs the training step, for ``train.log``, ``<run>/engine.json`` and ``summary.json``.

    ``{"engine": "deepspeed" | "ddp" | "single", "text": "...", "processes", "distributed_type",
    "backend", "device", "zero_stage" (DeepSpeed), "gradient_communication_dtype" (DeepSpeed),
    "deepspeed_version" (DeepSpeed)}``.
    """
    n = int(accelerator.num_processes)
    dtype = str(accelerator.distributed_type).rsplit(".", 1)[-1]
    backend = getattr(accelerator.state, "backend", None)
    out = {"processes": n, "distributed_type": dtype, "backend": backend, "device": str(accelerator.device)}
    stage = deepspeed_stage(accelerator)
    if stage is not None:
        import importlib.metadata

        cfg = accelerator.state.deepspeed_plugin.deepspeed_config
        comm = cfg.get("communication_data_type") or "fp32"
        out.update(engine="deepspeed", zero_stage=stage, gradient_communication_dtype=comm,
                   deepspeed_version=importlib.metadata.version("deepspeed"),
                   text=f"DeepSpeed ZeRO stage {stage} on {n} process(es) ({backend}, {accelerator.device}; "
                        f"gradients communicated in {comm})")
    elif n > 1:
        out.update(engine="ddp",
                   text=f"DistributedDataParallel on {n} processes ({backend}, {accelerator.device})")
    else:
        out.update(engine="single", text=f"single process ({accelerator.device})")
    return out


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

    def __getitem__(self, key):
        """``key``: an index (of :attr:`epoch`) or ``(epoch, index)`` from :class:`EpochIndices`,
        which persistent DataLoader workers need (their copy of ``self.epoch`` is never updated)."""
        epoch, i = key if isinstance(key, tuple) else (self.epoch, key)
        if epoch != self.epoch:
            self.set_epoch(epoch)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(mix_seed(self.seed, epoch, i))
            item = self.dataset[i]
        return {**item, "_index": torch.tensor(i)} if isinstance(item, dict) else item


class EpochIndices(torch.utils.data.Sampler):
    """``(epoch, index)`` pairs of a :class:`~geosem.train.batching.TrainSampler` (whose other
    attributes it passes through): the epoch travels with every index to the workers, so
    persistent workers load the epoch the main process is in."""

    def __init__(self, sampler):
        self.sampler = sampler

    def __getattr__(self, name: str):
        if name == "sampler":
            raise AttributeError(name)
        return getattr(self.sampler, name)

    def __iter__(self):
        epoch = self.sampler.epoch
        return ((epoch, i) for i in self.sampler)

    def __len__(self) -> int:
        return len(self.sampler)


def draw_seeds(seed: int, step: int, index: torch.Tensor) -> torch.Tensor:
    """``[B]`` int64 seeds of the loss's per-sample draws: ``mix_seed(run seed, step, dataset index)``."""
    return torch.tensor([mix_seed(seed, step, i) for i in index.reshape(-1).tolist()], dtype=torch.int64)


EVAL_DRAW_KEYS = {"no_ransac": 0x5A11, "ransac": 0x2A5C}  # solver mode -> its part of the eval draw seed


def eval_draw_seeds(seed: int, index: torch.Tensor, mode: str) -> torch.Tensor:
    """``[B]`` int64 seeds of the pose solver's per-sample draws in evaluation and validation:
    ``mix_seed(eval.seed, dataset index, solver mode)``, so a sample's pose depends neither on its
    batch (size, neighbours, position) nor on the process that solves it."""
    key = EVAL_DRAW_KEYS[mode]
    return torch.tensor([mix_seed(seed, i, key) for i in index.reshape(-1).tolist()], dtype=torch.int64)


def worker_init(worker_id: int) -> None:
    """DataLoader workers ignore SIGINT / SIGTERM / SIGHUP (the main process saves and stops them)."""
    import signal

    for name in ("SIGINT", "SIGTERM", "SIGHUP"):  # geosem.train.loop.STOP_CODES
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    from geosem.data.io import worker_init as data_worker_init

    data_worker_init(worker_id)


def _worker_init(workers: int):
    """``worker_init_fn`` for ``workers`` DataLoader workers (None without workers); makes the
    parent fork-safe for OpenCV first (:func:`geosem.data.io.before_fork`). Without workers this
    process loads the data and takes the loaders' malloc settings itself (a worker takes them in
    :func:`geosem.data.io.worker_init`; :func:`geosem.data.io.tune_malloc`)."""
    from geosem.data.io import before_fork, tune_malloc

    if not workers:
        tune_malloc()
        return None

    before_fork(workers)
    return worker_init


def train_loader(cfg, dataset: EpochSeeded, plan: BatchPlan, rank: int, pin: bool = False
                 ) -> torch.utils.data.DataLoader:
    """The training loader, with its own generator (see :func:`seed_train_loader`).

    Its workers are persistent (started once, not at every epoch or resume); every index carries
    its epoch (:class:`EpochIndices`). ``pin``: page-locked batches for the copy to an
    accelerator (``non_blocking``)."""
    sampler = EpochIndices(TrainSampler(len(dataset), plan, rank, cfg.run.seed))
    workers = int(cfg.data.num_workers)
    return torch.utils.data.DataLoader(
        dataset, batch_size=plan.shard(rank), sampler=sampler, collate_fn=collate_fn(cfg),
        num_workers=workers, worker_init_fn=_worker_init(workers), pin_memory=pin,
        persistent_workers=workers > 0, drop_last=False, generator=torch.Generator())


def pin_memory_for(device) -> bool:
    """Pin the loaders' batches for ``device``: an accelerator (CUDA / NPU), not the CPU."""
    return str(device).split(":")[0] in ("cuda", "npu")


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


def eval_loader(cfg, dataset, processes: int, rank: int, batch_size: int, pin: bool = False
                ) -> torch.utils.data.DataLoader:
    sampler = EvalSampler(len(dataset), processes, rank)
    indexed = Indexed(dataset, mix_seed(cfg.eval.seed, 0xE7A1))
    workers = int(cfg.data.num_workers)
    generator = torch.Generator()  # iter() draws from it, not from torch's global generator
    generator.manual_seed(mix_seed(cfg.eval.seed, rank))
    return torch.utils.data.DataLoader(
        indexed, batch_size=batch_size, sampler=sampler, collate_fn=collate_fn(cfg),
        num_workers=workers, worker_init_fn=_worker_init(workers), generator=generator, pin_memory=pin)


class Indexed(torch.utils.data.Dataset):
    """Adds ``_index`` (the dataset index) to every sample, for the de-duplicating gather.

    With ``seed``, sample ``i`` is loaded under torch's RNG seeded with ``(seed, i)`` (the caller's
    RNG state restored): a split whose samples draw an augmentation (the training split's random
    yaw roll, when evaluated) then gives the same sample in every evaluation, at any batch size
    and on any process (val / test samples carry fixed per-sample rolls in any case)."""

    def __init__(self, dataset, seed: int | None = None):
        self.dataset, self.seed = dataset, seed

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        if self.seed is None:
            item = dict(self.dataset[i])
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(mix_seed(self.seed, i))
                item = dict(self.dataset[i])
        item["_index"] = torch.tensor(i)
        return item


def build_optimizer(cfg, model: torch.nn.Module) -> torch.optim.Optimizer:
    """Adam (``train.protocol: shared``) or AdamW with eps 1e-8 (``denseflow``, DenseFlow's
    ``fetch_optimizer``) over the trainable parameters."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    betas = tuple(float(b) for b in cfg.train.betas)
    if str(cfg.train.protocol) == "denseflow":
        return torch.optim.AdamW(params, lr=cfg.train.lr, betas=betas, weight_decay=cfg.train.weight_decay,
                                 eps=1e-8)
    return torch.optim.Adam(params, lr=cfg.train.lr, betas=betas, weight_decay=cfg.train.weight_decay)


def restart_step(cfg, total_steps: int) -> int:
    """``train.protocol: denseflow``: the step at which the pose phase starts, where DenseFlow builds a
    new optimiser and scheduler: the first ``s`` with ``s / total >= model.denseflow.pose_start`` (the
    test the model's pose switch makes on ``batch['_progress']``); ``total_steps`` when never."""
    start = float(cfg.model.denseflow.pose_start)
    total = max(1, int(total_steps))
    s = max(0, math.ceil(start * total) - 1)
    while s < total and s / total < start:
        s += 1
    return s


def phase_steps(cfg, total_steps: int, phase: int) -> int:
    """Optimizer steps of protocol-denseflow phase ``phase`` (0: before the pose term, 1: after)."""
    r = restart_step(cfg, total_steps)
    return r if phase == 0 else int(total_steps) - r


def check_protocol(cfg) -> None:
    """Refuse settings ``train.protocol: denseflow`` would silently ignore."""
    t = cfg.train
    if str(t.protocol) != "denseflow":
        return
    if str(t.lr_schedule) != "constant" or int(t.warmup_steps) != 0:
        raise ValueError(f"train.protocol=denseflow lays out its own OneCycle schedule: leave "
                         f"train.lr_schedule=constant and train.warmup_steps=0 "
                         f"(got {t.lr_schedule}, {t.warmup_steps})")
    if str(cfg.model.backend) != "denseflow":
        raise ValueError(f"train.protocol=denseflow restarts at model.denseflow.pose_start, the DenseFlow "
                         f"back end's pose phase; model.backend is {cfg.model.backend}")
    if not 0.0 < float(t.onecycle_pct) < 1.0:
        raise ValueError(f"train.onecycle_pct must lie in (0, 1), got {t.onecycle_pct}")


def build_scheduler(cfg, optimizer, total_steps: int, phase: int = 0):
    """``shared``: warm-up then constant / cosine (``LambdaLR``). ``denseflow``: the OneCycle of phase
    ``phase`` (linear, ``onecycle_pct`` warm-up, no momentum cycling: DenseFlow's ``fetch_optimizer``)
    over ``onecycle_steps`` or, when 0, that phase's steps."""
    if str(cfg.train.protocol) == "denseflow":
        n = phase_steps(cfg, total_steps, phase)
        span = int(cfg.train.onecycle_steps) or max(1, n)
        if span < n:
            raise ValueError(f"train.onecycle_steps={span} is shorter than phase {phase} ({n} steps); "
                             f"set it >= {n} or 0 (the phase's own length)")
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer, float(cfg.train.lr), total_steps=span, pct_start=float(cfg.train.onecycle_pct),
            anneal_strategy="linear", cycle_momentum=False)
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

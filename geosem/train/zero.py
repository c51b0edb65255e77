"""DeepSpeed ZeRO-1 / ZeRO-2 in the trainer: config, optimizer and scheduler, bad steps, checkpoints.

Imported only when DeepSpeed is engaged (:func:`geosem.train.build.deepspeed_stage`), so a run
without DeepSpeed never imports deepspeed.

- **Config** (:func:`configure`): the DeepSpeed JSON (``launch/deepspeed_zero2.json``) gets the
  batch plan's sizes, ``gradient_clipping = train.grad_clip``, ``communication_data_type =
  fp32`` and an ``optimizer`` section built from ``train.*`` (torch's Adam, L2 weight decay as
  :func:`geosem.train.build.build_optimizer`). A JSON that enables ``bf16`` / ``fp16`` /
  ``torch_autocast``, communicates gradients in another dtype, sets its own optimizer or
  scheduler, or asks for ZeRO stage 0 or 3 is an :class:`~geosem.train.build.EngineError`
  naming the key: the model runs its own BF16 feature region and keeps the objective and the
  solver in FP32 (docs/devices.md), and the gradients are reduced in FP32.
- **Optimizer and scheduler** (:func:`prepare`): built by DeepSpeed through accelerate
  (``DummyOptim`` / ``DummyScheduler``): the engine creates the Adam from its config and the
  learning-rate schedule of :func:`geosem.train.build.build_scheduler` on it, and steps the
  schedule only after an applied step.
- **Bad steps** (:func:`poisoned`, :func:`after_engine_step`): under ZeRO-2 ``p.grad`` is None
  and the engine steps inside ``accelerator.backward``. A non-finite loss term turns the
  backward loss into NaN, so the gradients are NaN on every rank after the reduce-scatter; the
  engine sees a non-finite global gradient norm and skips the step itself (no update, no
  scheduler step, gradients cleared). The trainer reads the engine's verdict (``overflow``) and
  its global gradient norm, and agrees on the loss terms as without DeepSpeed.
- **Checkpoints**: the step folder holds our ``model.safetensors`` (the trainable weights,
  complete on every rank under ZeRO-1/2) next to ``deepspeed/`` (the engine's sharded
  checkpoint, :data:`TAG`: ``mp_rank_00_model_states.pt`` without the frozen parameters, one
  ``zero_pp_rank_<r>_mp_rank_00_optim_states.pt`` per process: the FP32 master partition and
  Adam moments, plus ``zero_to_fp32.py``). :func:`load_engine_state` restores it; the number of
  processes must be the one that saved it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch

from geosem.train import build
from geosem.train.build import EngineError
from geosem.train.checkpoint import ENGINE_TAG as TAG  # noqa: E402  (the engine checkpoint's tag)
from geosem.train.checkpoint import CheckpointError


def configure(acc, cfg, plan) -> dict:
    """Fill accelerate's DeepSpeed config for this run; EngineError for a setting that would
    break the precision split or the checkpoints. Returns the config."""
    plugin = acc.state.deepspeed_plugin
    c = plugin.deepspeed_config
    src = os.environ.get("ACCELERATE_DEEPSPEED_CONFIG_FILE") or "the DeepSpeed config"
    stage = int(c.get("zero_optimization", {}).get("stage", 0))
    if stage not in (1, 2):
        raise EngineError(f"{src}: zero_optimization.stage={stage}; geosem trains with ZeRO stage 1 or 2 "
                          f"(stage 3 partitions the weights, which validation and model.safetensors need "
                          f"whole; stage 0 has no engine-side bad-step check)")
    for key in ("bf16", "fp16"):
        if str(c.get(key, {}).get("enabled", False)).lower() in ("true", "auto"):
            raise EngineError(f"{src}: {key}.enabled={c[key]['enabled']}; DeepSpeed's {key} mode casts the "
                              f"whole model, frozen encoder, objective and solver included: set it to false "
                              f"(the model runs its own BF16 feature region, docs/devices.md)")
    if str(c.get("torch_autocast", {}).get("enabled", False)).lower() == "true":
        raise EngineError(f"{src}: torch_autocast.enabled=true reduce-scatters the gradients of Linear / "
                          f"Conv weights in BF16; set it to false (the model runs its own BF16 feature "
                          f"region)")
    comm = str(c.get("communication_data_type") or "fp32").lower()
    if comm not in ("fp32", "float32", "auto"):
        raise EngineError(f"{src}: communication_data_type={comm}; geosem reduces gradients in fp32")
    t = cfg.train
    optimizer = {"type": "Adam", "params": {
        "lr": float(t.lr), "betas": [float(b) for b in t.betas], "eps": 1e-8,
        "weight_decay": float(t.weight_decay), "torch_adam": True, "adam_w_mode": False}}
    for key, ours in (("optimizer", optimizer), ("scheduler", None)):
        if key in c and c[key] != ours:  # ours: a second trainer in this process (tests)
            raise EngineError(f"{src}: has a '{key}' section; geosem builds it from the train.* settings "
                              f"(train.lr, train.betas, train.weight_decay, train.lr_schedule): remove it")
    c["communication_data_type"] = "fp32"
    # DeepSpeed checks micro x accumulation x world == train_batch_size, which an uneven split
    # breaks; each process gets its own shard's sizes (they only enter DeepSpeed's bookkeeping:
    # the loop draws and weighs the samples)
    micro = plan.shard(int(getattr(acc, "process_index", 0)))
    c["train_micro_batch_size_per_gpu"] = micro
    c["gradient_accumulation_steps"] = plan.accumulation
    c["train_batch_size"] = micro * plan.accumulation * int(getattr(acc, "num_processes", plan.processes))
    c["gradient_clipping"] = float(t.grad_clip)
    c["optimizer"] = optimizer
    c.setdefault("zero_allow_untested_optimizer", True)
    return c


def prepare(acc, cfg, model: torch.nn.Module, total_steps: int):
    """``(engine, optimizer wrapper, scheduler wrapper)``: DeepSpeed builds the optimizer of its
    config and the schedule of :func:`geosem.train.build.build_scheduler` on it."""
    from accelerate.utils import DummyOptim, DummyScheduler

    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("the model has no trainable parameters")
    optimizer = DummyOptim(params, lr=float(cfg.train.lr), weight_decay=float(cfg.train.weight_decay))
    scheduler = DummyScheduler(optimizer,
                               lr_scheduler_callable=lambda opt: build.build_scheduler(cfg, opt, total_steps))
    engine, optimizer, scheduler = acc.prepare(model, optimizer, scheduler)
    if getattr(engine, "lr_scheduler", None) is None:
        raise EngineError("DeepSpeed did not take the learning-rate schedule (engine.lr_scheduler is None)")
    return engine, optimizer, scheduler


def poisoned(losses: dict[str, torch.Tensor]) -> torch.Tensor:
    """The loss to back-propagate: ``total``, or NaN when any term is non-finite.

    Multiplying by a constant 1.0 leaves the gradients bit-identical; by NaN it makes every
    gradient NaN, so that after the reduce-scatter the engine's global gradient norm is
    non-finite on every rank and the engine skips the step (it steps inside backward, before
    the trainer's loss agreement).
    """
    total = losses["total"]
    with torch.no_grad():
        terms = torch.stack([v.detach().float().reshape(()) for v in losses.values()])
        scale = torch.where(torch.isfinite(terms).all(), 1.0, math.nan).to(total.dtype)
    return total * scale


def after_engine_step(tr, sums: dict[str, torch.Tensor]) -> tuple[dict, list[str], bool]:
    """The step's ``(mean terms, bad names, stop)`` after the engine stepped (or skipped).

    The gradient verdict is the engine's (``optimizer.overflow``: a non-finite global gradient
    norm); ``tr.grad_norm`` is its global gradient norm (inf on a skipped step).
    """
    engine = tr.model
    overflow = bool(getattr(engine.optimizer, "overflow", False))
    norm = engine.get_global_grad_norm()
    tr.grad_norm = float(norm) if norm is not None else math.nan
    mean, bad, stop = tr._agree(sums, not overflow)
    if bad and not overflow:  # poisoned() makes this impossible; never hide an applied bad step
        raise RuntimeError(f"step {tr.state.global_step}: non-finite {', '.join(bad)} but DeepSpeed applied "
                           f"the step (its gradient norm {tr.grad_norm} was finite)")
    return mean, bad, stop


def load_engine_state(tr, path: Path, state) -> None:
    """Restore the engine's optimizer / scheduler / master-weight shards from checkpoint ``path``.

    CheckpointError (naming why) for a checkpoint without DeepSpeed state, one resumed without
    DeepSpeed, or one saved by another number of processes.
    """
    folder = Path(path) / "deepspeed"
    if tr.zero_stage is None:
        raise CheckpointError(f"{path} was trained under DeepSpeed: its optimizer state is the engine's "
                              f"sharded checkpoint {folder}; resume it under DeepSpeed (launch/launch.sh "
                              f"deepspeed), or get its weights out with {folder}/zero_to_fp32.py "
                              f"(docs/training.md)")
    if state.engine != "deepspeed" or not (folder / TAG).is_dir():
        raise CheckpointError(f"{path} has no DeepSpeed engine state ({folder / TAG} is missing; trained "
                              f"without DeepSpeed?): resume it without DeepSpeed")
    if state.processes != tr.plan.processes:
        raise CheckpointError(f"{path}: its ZeRO shards were saved by {state.processes} process(es), this "
                              f"run has {tr.plan.processes}; resume it on {state.processes}")
    load_path, _ = tr.model.load_checkpoint(str(folder), tag=TAG, load_module_strict=False,
                                            load_optimizer_states=True, load_lr_scheduler_states=True)
    if load_path is None:
        raise CheckpointError(f"{folder / TAG}: DeepSpeed could not load it")

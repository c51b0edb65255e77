"""The training loop: build, resume, step (with bad-step skipping), validate, checkpoint.

One process or many (``accelerate launch`` / ``torchrun``): the script does not change. Every
optimizer step consumes one global batch (:mod:`geosem.train.batching`). Per step a single
all-reduce carries the loss terms, their finiteness flags, the gradient flag and the stop
request, so all processes agree on skipping a bad step and on stopping after a signal.
"""

from __future__ import annotations

import contextlib
import math
import signal
import time
from pathlib import Path

import torch

from geosem.train import build
from geosem.train.batching import resolve_batch
from geosem.train.checkpoint import CheckpointWriter, check_weights_fit, load_model_weights, restore_rng
from geosem.train.evaluate import VizCollector, predict_modes, to_device
from geosem.train.runlog import LOG, RANK_LOCAL, TBLogger
from geosem.train.state import RunState, check_resume_config, config_yaml

# signals that save a checkpoint and stop (exit 128 + signal); SIGHUP: the terminal closed
STOP_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143,
              **({signal.SIGHUP: 129} if hasattr(signal, "SIGHUP") else {})}


class BadStepLimit(RuntimeError):
    """``train.max_bad_steps`` consecutive steps had a non-finite loss or gradient."""


class Trainer:
    def __init__(self, cfg, run_dir: Path, resume: Path | None = None, stop_at_step: int = 0,
                 model: torch.nn.Module | None = None, extend: bool = False):
        self.cfg, self.run_dir, self.stop_at_step, self.extend = cfg, Path(run_dir), stop_at_step, extend
        self.stop_signal: int | None = None
        self.resume_from = resume
        self._setup(model)
        self.state = RunState()
        if resume is not None:
            self._resume(resume)
        self.loss_history: list[float] = []  # global total loss of every step (tests, bench)
        self.last_grad_norm: torch.Tensor | None = None  # of the last applied step (the clip's)
        self.last_val: dict[str, float] = {}
        self.flops_per_sample: float | None = None  # counted at the session's first step
        from geosem.train.perf import peak_tflops

        self.peak_tflops, self.peak_source = peak_tflops(torch.device(self.acc.device),
                                                         str(cfg.train.mixed_precision) == "bf16")

    # ---- build ----------------------------------------------------------------------------
    def _setup(self, model) -> None:
        from devices import seed_everything

        cfg = self.cfg
        self.device, processes = build.start_processes(cfg, LOG)
        self.plan = resolve_batch(cfg.train.global_batch, cfg.train.per_device_batch, processes)
        acc = build.make_accelerator(self.device, allow_deepspeed=True, mixed_precision="no",
                                     gradient_accumulation_steps=self.plan.accumulation)
        self.acc = acc
        self.zero_stage = build.deepspeed_stage(acc)  # None: no DeepSpeed
        if self.zero_stage is not None:
            from geosem.train.zero import configure

            configure(acc, cfg, self.plan)
        seed_everything(int(cfg.run.seed))
        model = model if model is not None else build.build_model(cfg)
        self.train_set = build.EpochSeeded(build.build_dataset(cfg, "train"), cfg.run.seed)
        self.val_set = build.build_dataset(cfg, "val") if cfg.train.val_every >= 0 else None
        self._report_skipped_lines()
        self.loader = build.train_loader(cfg, self.train_set, self.plan, acc.process_index,
                                         pin=build.pin_memory_for(acc.device))
        self.total_steps = self._total_steps()
        build.check_protocol(cfg)
        if self.zero_stage is not None and str(cfg.train.protocol) != "shared":
            raise ValueError(f"train.protocol={cfg.train.protocol} restarts the optimiser mid-run, which "
                             f"this loop does not do inside DeepSpeed's engine; use a DDP launch")
        if self.zero_stage is None:
            optimizer = build.build_optimizer(cfg, model)
            self.model, self.optimizer = acc.prepare(model, optimizer)
            self.scheduler = build.build_scheduler(cfg, self.optimizer.optimizer, self.total_steps)
        else:  # DeepSpeed builds the optimizer and the scheduler (geosem.train.zero)
            from geosem.train.zero import prepare

            self.model, self.optimizer, self.scheduler = prepare(acc, cfg, model, self.total_steps)
        seed_everything(int(build.mix_seed(cfg.run.seed, acc.process_index)) % 2**32)
        self.ckpt = CheckpointWriter(self.run_dir, acc, cfg.train.keep_last,
                                     engine=self.model if self.zero_stage is not None else None)
        if self.resume_from is not None:  # incompatible weights are refused before tb/ is written
            check_weights_fit(self.unwrapped, Path(self.resume_from) / "model.safetensors")
        self.tb = TBLogger(self.run_dir / "tb", acc.is_main_process)
        self.engine = build.engine_description(acc)
        self.grad_norm = float("nan")  # DeepSpeed: the engine's global gradient norm of the last step
        LOG.info("engine: %s", self.engine["text"])
        if acc.is_main_process:
            from geosem.train.serialize import write_json

            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json(self.run_dir / "engine.json", self.engine)
        LOG.info("%s; %d steps per epoch, %d steps in all; device %s", self.plan.describe(),
                 self.steps_per_epoch, self.total_steps, acc.device)

    def _report_skipped_lines(self) -> None:
        for name, ds in (("train", self.train_set.dataset), ("val", self.val_set)):
            bad = getattr(ds, "bad_lines", None)
            if bad:
                LOG.warning("%s split: %d malformed label line(s) skipped (data.skip_bad_samples=true); "
                            "first: %s", name, len(bad), bad[0])

    @property
    def steps_per_epoch(self) -> int:
        return self.loader.sampler.steps_per_epoch

    def _total_steps(self) -> int:
        if self.cfg.train.max_steps > 0:
            return int(self.cfg.train.max_steps)
        return int(self.cfg.train.epochs) * self.steps_per_epoch

    def unwrapped_grid(self):
        from geosem.geometry import BEVGrid

        g = self.cfg.model.grid
        return BEVGrid(g.n, g.extent, g.n_z, g.z_min, g.z_max, bool(g.front_only))

    @property
    def unwrapped(self) -> torch.nn.Module:
        return build.unwrap_model(self.acc, self.model)

    # ---- resume ---------------------------------------------------------------------------
    def _resume(self, path: Path) -> None:
        from geosem.train.checkpoint import load_checkpoint

        ck = load_checkpoint(path, self.acc.process_index)
        check_resume_config(ck["config_yaml"], self.cfg, path, extend=self.extend)
        state = RunState.from_dict(ck["trainer"])
        load_model_weights(self.unwrapped, ck["model"], str(path / "model.safetensors"))
        self.state = state
        if self.state.phase:  # the pose phase's scheduler (built first: it resets the learning rate)
            self.scheduler = build.build_scheduler(self.cfg, self.optimizer.optimizer, self.total_steps,
                                                   self.state.phase)
        if self.zero_stage is not None or state.engine == "deepspeed":
            from geosem.train.zero import load_engine_state

            load_engine_state(self, path, state)
        else:
            self.optimizer.optimizer.load_state_dict(ck["optimizer"])
        self.state.last_checkpoint = str(path)
        from geosem.train.ranks import assert_same

        assert_same("the resumed checkpoint and step", (str(path), self.state.global_step))
        self.scheduler.load_state_dict(self.state.scheduler)
        if self.state.processes != self.plan.processes:
            LOG.warning("resuming a %d-process run on %d processes: data order is kept, RNG streams are not",
                        self.state.processes, self.plan.processes)
        self._restore_rng(ck, path)
        LOG.info("resumed %s at step %d (epoch %d, step %d of the epoch)", path, self.state.global_step,
                 self.state.epoch, self.state.step_in_epoch)

    def _restore_rng(self, ck: dict, path: Path) -> None:
        from geosem.train.checkpoint import CheckpointError

        if ck["rng"] is None:
            why = f"{path} has no RNG state (rng_rank*.json / .safetensors)"
            if self.cfg.run.deterministic:
                raise CheckpointError(f"{why}: run.deterministic=true cannot resume it exactly; resume an "
                                      f"earlier checkpoint, or set run.deterministic=false to go on anyway")
            LOG.warning("%s: continuing with fresh RNG streams, the run will not repeat exactly", why)
            return
        if not ck["rng_is_own"] and self.state.processes == self.plan.processes:
            LOG.warning("%s has no RNG state of process %d; using process 0's", path, self.acc.process_index,
                        extra=RANK_LOCAL)
        restore_rng(ck["rng"])

    # ---- signals --------------------------------------------------------------------------
    def _on_signal(self, signum, frame) -> None:
        if self.stop_signal is not None:
            raise KeyboardInterrupt
        self.stop_signal = signum
        LOG.warning("%s received: finishing this step, saving a checkpoint and exiting "
                    "(send it again to abort without saving)", signal.Signals(signum).name)

    def _install_signals(self) -> dict:
        old = {}
        for s in STOP_CODES:
            try:
                old[s] = signal.signal(s, self._on_signal)
            except ValueError:  # not the main thread
                pass
        return old

    # ---- one step -------------------------------------------------------------------------
    def _micro_step(self, batch: dict) -> dict[str, torch.Tensor]:
        from devices import fp32_region
        from geosem.losses.reduce import global_batch, sample_draws

        if "_index" in batch:  # per-sample draws of the loss (geosem.losses.objective)
            batch["_draw_seed"] = build.draw_seeds(self.cfg.run.seed, self.state.global_step, batch["_index"])
        # staged objectives (DenseFlow's pose term): the share of training done
        batch["_progress"] = self.state.global_step / max(1, self.total_steps)
        draws = sample_draws(batch["_draw_seed"]) if "_draw_seed" in batch else contextlib.nullcontext()
        with self.acc.accumulate(self.model):
            with draws:  # the model's own random ops (dropout), keyed by sample as the loss's
                pred = self.model(batch)
            with fp32_region(pred, device=self.acc.device) as pred32, global_batch(self.acc.num_processes):
                losses = self.unwrapped.loss(pred32, batch)
            if self.zero_stage is None:
                self.acc.backward(losses["total"])
            else:  # the engine steps inside backward: a non-finite term must reach its gradient norm
                from geosem.train.zero import poisoned

                self.acc.backward(poisoned(losses))
        self._last = ({k: v.detach() if torch.is_tensor(v) else v for k, v in pred.items()}, batch)
        return {k: v.detach().float() for k, v in losses.items()}

    def _counted_micro_step(self, batch: dict) -> dict[str, torch.Tensor]:
        """:meth:`_micro_step`; the session's first one also counts its FLOPs (forward + backward;
        the counter only watches the ops, the numbers are the same)."""
        if self.flops_per_sample is not None:
            return self._micro_step(batch)
        from geosem.train.perf import count_flops

        out, flops = count_flops(lambda: self._micro_step(batch))
        self.flops_per_sample = flops / max(1, self.plan.shard(self.acc.process_index))
        return out

    def _grad_norm_and_clip(self) -> torch.Tensor | None:
        """The global gradient norm (a device tensor, read at the next log), clipped to
        ``train.grad_clip`` when it is > 0; None where the gradients are not held here."""
        clip = float(self.cfg.train.grad_clip)
        if clip > 0:
            norm = self.acc.clip_grad_norm_(self.model.parameters(), clip)
        else:  # the gradients are already all-reduced: the local norm is the global one
            grads = [p.grad for p in self.unwrapped.parameters() if p.grad is not None]
            norm = torch.nn.utils.get_total_norm(grads) if grads else None
        if norm is None:
            return None
        return norm.detach() if torch.is_tensor(norm) else torch.tensor(float(norm))

    def _grads_finite(self) -> torch.Tensor:
        """A 0-d bool tensor on the device (no host sync: :meth:`_agree` reads it with the losses)."""
        grads = [p.grad for p in self.unwrapped.parameters() if p.grad is not None]
        if not grads:
            return torch.ones((), dtype=torch.bool, device=self.acc.device)
        return torch.stack([torch.isfinite(g).all() for g in grads]).all()

    def _agree(self, terms: dict[str, torch.Tensor], grads_ok) -> tuple[dict, list[str], bool]:
        """One all-reduce and one device-to-host copy: global mean of each term, the names of
        non-finite ones, stop flag. ``grads_ok``: a bool or a 0-d bool tensor."""
        names = sorted(terms)
        dev = self.acc.device
        vals = torch.stack([terms[k] for k in names]).to(dev)
        finite = torch.isfinite(vals)
        grads_bad = (~torch.as_tensor(grads_ok, device=dev)).float().reshape(1)
        stop = torch.tensor([float(self.stop_signal is not None)], device=dev)
        vec = torch.cat([torch.where(finite, vals, torch.zeros_like(vals)), (~finite).float(),
                         grads_bad, stop])
        vec = self.acc.reduce(vec, "sum") if self.acc.num_processes > 1 else vec
        vec = vec.tolist()  # the step's one host sync
        n = len(names)
        mean = {k: float(vec[i]) / self.plan.processes for i, k in enumerate(names)}
        bad = [k for i, k in enumerate(names) if vec[n + i] > 0]
        if vec[2 * n] > 0 and not bad:
            bad = ["gradient"]
        return mean, bad, bool(vec[2 * n + 1] > 0)

    def _maybe_restart(self) -> None:
        """``train.protocol: denseflow``: at the pose phase's first step, DenseFlow's new optimiser
        (the AdamW moments and step counts cleared) and a new OneCycle; ``state.phase`` records it
        for an exact resume."""
        if str(self.cfg.train.protocol) != "denseflow" or self.state.phase:
            return
        if self.state.global_step < build.restart_step(self.cfg, self.total_steps):
            return
        opt = self.optimizer.optimizer
        opt.state.clear()
        self.scheduler = build.build_scheduler(self.cfg, opt, self.total_steps, phase=1)
        self.state.phase = 1
        LOG.info("step %d: pose phase (model.denseflow.pose_start=%s): new AdamW state and OneCycle "
                 "schedule (train.protocol=denseflow)", self.state.global_step,
                 self.cfg.model.denseflow.pose_start)

    def _step(self, it) -> tuple[dict, list[str], bool, float, float]:
        from devices import synchronize

        self._maybe_restart()
        t0 = time.perf_counter()
        data_s = 0.0
        sums: dict[str, torch.Tensor] = {}
        for _ in range(self.plan.accumulation):
            td = time.perf_counter()
            batch = to_device(next(it), self.acc.device)
            data_s += time.perf_counter() - td
            for k, v in self._counted_micro_step(batch).items():
                sums[k] = sums.get(k, 0) + v / self.plan.accumulation
        if self.zero_stage is not None:
            from geosem.train.zero import after_engine_step

            mean, bad, stop = after_engine_step(self, sums)
            synchronize(self.acc.device)
            return mean, bad, stop, data_s, time.perf_counter() - t0 - data_s
        mean, bad, stop = self._agree(sums, self._grads_finite())
        if bad:
            self.optimizer.zero_grad(set_to_none=True)
        else:
            self.last_grad_norm = self._grad_norm_and_clip()
            self.optimizer.step()
            self.scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
        synchronize(self.acc.device)
        return mean, bad, stop, data_s, time.perf_counter() - t0 - data_s

    def _count_bad(self, bad: list[str]) -> None:
        s = self.state
        if not bad:
            s.bad_consecutive = 0
            return
        s.bad_consecutive += 1
        s.bad_total += 1
        LOG.warning("step %d skipped: non-finite %s (%d consecutive, %d in all)", s.global_step,
                    ", ".join(bad), s.bad_consecutive, s.bad_total)
        if s.bad_consecutive >= self.cfg.train.max_bad_steps:
            raise BadStepLimit(
                f"stopping: {s.bad_consecutive} consecutive steps had a non-finite loss or gradient "
                f"(train.max_bad_steps={self.cfg.train.max_bad_steps}); last bad terms: {', '.join(bad)}; "
                f"the last good checkpoint (saved after a finite step) is "
                f"{s.last_good_checkpoint or 'none (no checkpoint was saved after a finite step)'}")

    # ---- validation and checkpoints -------------------------------------------------------
    def validate(self) -> dict[str, float]:
        """Metrics of the validation split (``loc_mean_m``, ``n_failed``, ...; see metrics.py)."""
        n = self.cfg.train.val_max_samples
        val = self.val_set  # the first n samples exactly: the set does not depend on batch or process count
        val = torch.utils.data.Subset(val, range(n)) if 0 < n < len(val) else val
        loader = build.eval_loader(self.cfg, val, self.acc.num_processes, self.acc.process_index,
                                   self.cfg.eval.batch_size, pin=build.pin_memory_for(self.acc.device))
        samples = VizCollector(self.cfg.train.val_images, self.cfg) if self._log_images() else None
        rows = predict_modes(self.unwrapped, loader, self.acc, ("no_ransac",), self.cfg.eval.seed,
                             progress=self.cfg.train.progress, on_batch=samples, desc="validation",
                             sample_forward=self.cfg.eval.sample_forward)["no_ransac"]
        if samples is not None:
            self.tb.sample_figures("val/sample", samples.samples, self.state.global_step)
        from geosem.train.metrics import metrics_from_rows

        m = metrics_from_rows(rows, kitti=self.cfg.data.dataset == "kitti")
        self.last_val = {k: float(v) for k, v in m.items()}
        self.tb.scalars({f"val/{k}": v for k, v in m.items() if not math.isnan(v)}, self.state.global_step)
        LOG.info("validation at step %d: mean localisation error %.2f m, median %.2f m, mean yaw error "
                 "%.1f deg (%d samples, %d failed)", self.state.global_step, m["loc_mean_m"],
                 m["loc_median_m"], m["ori_mean_deg"], m["n_samples"], m["n_failed"])
        return m

    def _good_now(self) -> bool:
        """The last step was finite and so are the weights (a checkpoint fit to fall back on)."""
        if self.state.bad_consecutive:
            return False
        return all(bool(torch.isfinite(p).all()) for p in self.unwrapped.parameters())

    def _log_images(self) -> bool:
        return self.acc.is_main_process and self.cfg.train.val_images > 0 and self.tb.writer is not None

    def save(self) -> Path:
        s = self.state
        s.scheduler = self.scheduler.state_dict()
        s.processes, s.per_device = self.plan.processes, self.plan.per_device
        good = self._good_now()
        before = s.last_good_checkpoint
        if good:
            s.last_good_checkpoint = str(self.ckpt.root / f"step_{s.global_step:08d}")
        protect = (Path(before),) if before and not good else ()
        s.engine = self.engine["engine"]
        # under DeepSpeed the optimizer state is the engine's sharded checkpoint (CheckpointWriter)
        optim_sd = self.optimizer.optimizer.state_dict() if self.zero_stage is None else {}
        path = self.ckpt.save(s.global_step, self.unwrapped.trainable_state_dict(),
                              optim_sd, s.to_dict(), config_yaml(self.cfg),
                              str(self.cfg.model.encoder.path), protect=protect)
        s.last_checkpoint = str(path)
        return path

    def _validate_and_save(self) -> None:
        if self.val_set is None:
            self.save()
            return
        m = self.validate()
        improved = better_validation(m, self.state)
        if improved:
            self.state.best_val, self.state.best_step = float(m["loc_mean_m"]), self.state.global_step
            self.state.best_failed = int(m["n_failed"])
        path = self.save()
        if improved:
            self.ckpt.mark_best(path)
            LOG.info("new best checkpoint (%.3f m, %d failed solves) at step %d", m["loc_mean_m"],
                     m["n_failed"], self.state.global_step)
        elif m["n_failed"]:
            LOG.warning("validation at step %d: %d of %d solves failed (best is chosen on fewer failures "
                        "first)", self.state.global_step, m["n_failed"], m["n_samples"])


def better_validation(m: dict, state: RunState) -> bool:
    """Does validation ``m`` beat the best so far? Fewer failed solves first, then a lower mean
    localisation error (a failed solve's tile-centre fallback never counts as a good one)."""
    err, failed = float(m["loc_mean_m"]), int(m["n_failed"])
    if not (m["n_samples"] and math.isfinite(err)) or failed >= m["n_samples"]:
        return False
    if state.best_step < 0:
        return True
    return (failed, err) < (state.best_failed, state.best_val)

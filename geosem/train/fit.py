"""The epoch loop around :class:`geosem.train.loop.Trainer`: progress, logs, stops and exits.

``fit`` returns the process exit status: 0 when the run reached its last step (or
``stop_at_step``), 130 / 143 / 129 after SIGINT / SIGTERM / SIGHUP (a checkpoint was saved first). A run that
hits ``train.max_bad_steps`` or any other error logs where it stopped and raises.
"""

from __future__ import annotations

import faulthandler
import signal
import time
from pathlib import Path

from tqdm.contrib.logging import logging_redirect_tqdm

from geosem.exits import shutdown_loader_iter
from geosem.train.build import seed_train_loader
from geosem.train.loop import STOP_CODES, BadStepLimit, Trainer
from geosem.train.perf import Meter, RunStats, hms, memory_capacity, write_summary
from geosem.train.runlog import LOG


def _perf_scalars(tr: Trainer, m: Meter) -> dict[str, float]:
    """Times (rank 0 and the maximum over the ranks), throughput, FLOPs and memory of an interval."""
    from devices import memory_stats, reset_peak_memory
    from geosem.train.ranks import max_over_ranks

    dev = tr.acc.device
    train_s = m.train_s()
    mem = memory_stats(dev)
    cap = memory_capacity(dev)
    pct = 100.0 * mem["reserved_bytes"] / cap if cap else float("nan")
    local = [m.data_s / m.n, m.compute_s / m.n, float(mem["peak_bytes"]), float(mem["reserved_bytes"]),
             pct if cap else -1.0, float(mem["allocated_bytes"])]
    data_max, compute_max, peak, reserved, pct_max, alloc = max_over_ranks(local, dev)
    reset_peak_memory(dev)  # the next interval's peak is its own
    out = {"perf/samples_per_s": m.n * tr.plan.global_batch / train_s, "perf/step_s": train_s / m.n,
           "perf/step_data_s": local[0], "perf/step_compute_s": local[1],
           "perf/step_data_s_max_rank": data_max, "perf/step_compute_s_max_rank": compute_max,
           "perf/excluded_s": m.excluded_s, "perf/mem_allocated_mib": alloc / 2**20,
           "perf/mem_peak_mib": peak / 2**20, "perf/mem_reserved_mib": reserved / 2**20}
    if pct_max >= 0:
        out["perf/mem_reserved_pct"] = pct_max
    if tr.flops_per_sample:
        tflops = tr.flops_per_sample * tr.plan.global_batch / (train_s / m.n) / tr.plan.processes / 1e12
        out["perf/tflops_per_device"] = tflops
        if tr.peak_tflops:
            out["perf/mfu_pct"] = 100.0 * tflops / tr.peak_tflops
    return out


def _scalars(tr: Trainer, m: Meter, stats: RunStats) -> dict[str, float]:
    out = {f"train/loss/{k}": v / m.n for k, v in m.terms.items()}
    out.update({"train/lr": tr.scheduler.get_last_lr()[0], "train/bad_steps_total": tr.state.bad_total})
    if m.norms:
        out["train/grad_norm"] = float(m.grad_norm) / m.norms
    out.update(_perf_scalars(tr, m))
    stats.train_s += m.train_s()
    stats.samples += m.n * tr.plan.global_batch
    stats.peak_bytes = max(stats.peak_bytes, int(out["perf/mem_peak_mib"] * 2**20))
    out["perf/elapsed_s"] = stats.wall_s()
    out["perf/eta_s"] = (tr.total_steps - tr.state.global_step) * out["perf/step_s"]
    return out


def step_line(step: int, total: int, values: dict[str, float]) -> str:
    """The ``train.log`` line of a scalar log: every loss term, lr, grad norm, samples/s, the step
    time split (rank 0, max over ranks), TFLOPS / MFU, memory, elapsed time and ETA."""
    v = values
    terms = " ".join(f"{k[len('train/loss/'):]}={x:.4g}" for k, x in sorted(v.items())
                     if k.startswith("train/loss/"))
    line = f"step {step}/{total} loss {terms} lr={v['train/lr']:.3g}"
    if "train/grad_norm" in v:
        line += f" grad_norm={v['train/grad_norm']:.4g}"
    line += (f" samples/s={v['perf/samples_per_s']:.2f} data={v['perf/step_data_s']:.3f}s "
             f"compute={v['perf/step_compute_s']:.3f}s")
    if "perf/step_data_s_max_rank" in v:
        line += (f" (max over ranks: data={v['perf/step_data_s_max_rank']:.3f}s "
                 f"compute={v['perf/step_compute_s_max_rank']:.3f}s)")
    if "perf/tflops_per_device" in v:
        line += f" tflops/device={v['perf/tflops_per_device']:.3g}"
    if "perf/mfu_pct" in v:
        line += f" mfu={v['perf/mfu_pct']:.2f}%"
    if "perf/mem_reserved_mib" in v:
        pct = f" ({v['perf/mem_reserved_pct']:.1f}%)" if "perf/mem_reserved_pct" in v else ""
        line += f" mem reserved={v['perf/mem_reserved_mib']:.0f}MiB{pct} peak={v['perf/mem_peak_mib']:.0f}MiB"
    if "perf/elapsed_s" in v:
        line += f" elapsed={hms(v['perf/elapsed_s'])} eta={hms(v['perf/eta_s'])}"
    return line


def _progress(tr: Trainer):
    if not (tr.acc.is_main_process and tr.cfg.train.progress):
        return None
    from tqdm.auto import tqdm

    # disable=None: no bar when stderr is not a TTY (a redirected log would get every update)
    return tqdm(total=tr.total_steps, initial=tr.state.global_step, unit="step", dynamic_ncols=True,
                desc=tr.run_dir.name, disable=None)


def _due(step: int, every: int) -> bool:
    return every > 0 and step % every == 0


def _log_images(tr: Trainer, step: int, bad: list[str]) -> None:
    """TensorBoard images of the last step; never after a skipped step (its outputs may be NaN) and
    never fatal (a side path must not end a run)."""
    if bad:
        LOG.info("images of step %d not logged: the step was skipped (non-finite %s)", step, ", ".join(bad))
        return
    try:
        pred, batch = tr._last
        tr.tb.images(pred, batch, tr.unwrapped_grid(), step)
    except Exception as e:  # noqa: BLE001 (a broken visualisation must not stop training)
        LOG.warning("images of step %d not logged: %s: %s", step, type(e).__name__, e)


def _after_step(tr: Trainer, meter: Meter, stats: RunStats, bar, terms: dict, end_of_epoch: bool,
                bad: list[str] = ()) -> None:
    s, t = tr.state, tr.cfg.train
    if meter.n and (_due(s.global_step, t.log_every) or s.global_step == tr.total_steps):
        values = _scalars(tr, meter, stats)
        stats.last = values
        tr.tb.scalars(values, s.global_step)
        _say_once_why_no_mfu(tr, values)
        LOG.info("%s", step_line(s.global_step, tr.total_steps, values))
        if bar is not None:
            bar.set_postfix(loss=f"{values.get('train/loss/total', float('nan')):.4f}",
                            samples_s=f"{values['perf/samples_per_s']:.1f}")
        meter.reset()
    t0 = time.perf_counter()  # images, validation and checkpoints stay out of samples/s
    if _due(s.global_step, t.image_every) and tr.acc.is_main_process:
        _log_images(tr, s.global_step, list(bad))
    validate = t.val_every >= 0 and (_due(s.global_step, t.val_every) or (t.val_every == 0 and end_of_epoch))
    if validate:
        tr._validate_and_save()
        stats.last_val = dict(getattr(tr, "last_val", {}) or {})
    elif _due(s.global_step, t.ckpt_every):
        tr.save()
    meter.excluded_s += time.perf_counter() - t0


def _say_once_why_no_mfu(tr: Trainer, values: dict) -> None:
    if getattr(tr, "_mfu_said", False):
        return
    tr._mfu_said = True
    if "perf/tflops_per_device" not in values:
        LOG.info("TFLOPS and MFU not reported: the FLOP count of the first step failed or counted nothing")
    elif "perf/mfu_pct" not in values:
        LOG.info("MFU not reported: %s", tr.peak_source)
    else:
        LOG.info("MFU against %.4g TFLOPS per device (%s); %.3g GFLOPs per sample (forward + backward)",
                 tr.peak_tflops, tr.peak_source, tr.flops_per_sample / 1e9)


def _run_epochs(tr: Trainer, bar, stats: RunStats) -> tuple[int, str]:
    meter = Meter()
    s = tr.state
    while s.global_step < tr.total_steps:
        tr.train_set.set_epoch(s.epoch)
        tr.loader.sampler.set_epoch(s.epoch, s.step_in_epoch)
        seed_train_loader(tr.loader, tr.cfg.run.seed, tr.acc.process_index, s.epoch)
        it = tr._train_iter = iter(tr.loader)  # fit() ends its workers on every exit path
        end = False
        while not end and s.global_step < tr.total_steps:
            terms, bad, stop, data_s, compute_s = tr._step(it)
            s.global_step += 1
            s.step_in_epoch += 1
            s.samples_seen += tr.plan.global_batch
            tr.loss_history.append(terms.get("total", float("nan")))
            tr._count_bad(bad)
            if not bad:
                meter.add(terms, data_s, compute_s, tr.last_grad_norm)
            end = s.step_in_epoch == tr.steps_per_epoch
            if end:
                s.epoch, s.step_in_epoch = s.epoch + 1, 0
            if bar is not None:
                bar.update(1)
            _after_step(tr, meter, stats, bar, terms, end, bad)
            if stop:
                signum = tr.stop_signal or signal.SIGTERM
                return _stop(tr, signum), f"signal {signal.Signals(signum).name}"
            if tr.stop_at_step and s.global_step >= tr.stop_at_step:
                tr.save()
                return 0, "stop_at_step"
        it = tr._train_iter = None  # ends this epoch's workers (as `del it` did)
    if tr.state.last_checkpoint.rsplit("_", 1)[-1] != f"{s.global_step:08d}":
        tr.save()
    return 0, "finished"


def _stop(tr: Trainer, signum: int) -> int:
    path = tr.save()
    LOG.warning("stopped by %s at step %d; checkpoint %s; continue with --resume auto",
                signal.Signals(signum).name, tr.state.global_step, path)
    return STOP_CODES.get(signum, 1)


def enable_faulthandler(run_dir: Path, rank: int) -> None:
    """Tracebacks of hard crashes (segfault, abort, fatal signal) on every rank: rank 0 into
    ``<run>/faults.log``, rank ``r`` into ``<run>/logs/faults_rank<r>.log``."""
    path = Path(run_dir) / "faults.log" if rank == 0 else Path(run_dir) / "logs" / f"faults_rank{rank}.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    faulthandler.enable(open(path, "a"))  # noqa: SIM115 (lives as long as the run)


def _check_some_step_counted(tr: Trainer, ran: int, bad: int) -> None:
    """A run whose every step was skipped as non-finite learned nothing: BadStepLimit (exit 1),
    not a success (label offsets outside the tile did exactly that)."""
    if ran > 0 and bad == ran:
        raise BadStepLimit(f"every one of the {ran} steps of this run was skipped (non-finite loss or "
                           f"gradient; train.max_bad_steps={tr.cfg.train.max_bad_steps} was never reached): "
                           f"nothing was learned; check the data (geosem check-data --targets) and the "
                           f"learning rate")


def fit(tr: Trainer) -> int:
    """Train to the end (or a stop); ``summary.json`` is written on every exit (main process)."""
    enable_faulthandler(tr.run_dir, tr.acc.process_index)
    stats = RunStats()
    code, reason = None, "error"
    old = tr._install_signals()
    bar = _progress(tr)
    first_step, first_bad = tr.state.global_step, tr.state.bad_total
    try:
        with logging_redirect_tqdm(loggers=[LOG]):  # log lines print above the bar, not inside it
            code, reason = _run_epochs(tr, bar, stats)
        _check_some_step_counted(tr, tr.state.global_step - first_step, tr.state.bad_total - first_bad)
    except BaseException as e:
        code = 1
        reason = f"error {type(e).__name__}: {e}"
        if isinstance(e, KeyboardInterrupt):
            reason = "aborted (a second signal, or Ctrl-C, without saving)"
        else:
            LOG.error("training failed at step %d (epoch %d): %s: %s; last checkpoint: %s",
                      tr.state.global_step, tr.state.epoch, type(e).__name__, e,
                      tr.state.last_checkpoint or "none")
        raise
    finally:
        shutdown_loader_iter(getattr(tr, "_train_iter", None))  # an error must not leave workers alive
        # persistent training workers (build.train_loader) live in the loader's own iterator
        shutdown_loader_iter(getattr(getattr(tr, "loader", None), "_iterator", None))
        tr._train_iter = None
        if bar is not None:
            bar.close()
        tr.tb.close()
        for s, h in old.items():
            signal.signal(s, h)
        if tr.acc.is_main_process:
            write_summary(tr.run_dir / "summary.json", tr, stats, reason, code)
    if code == 0:
        LOG.info("finished at step %d; best validation %.3f m at step %d; checkpoints under %s; %s",
                 tr.state.global_step, tr.state.best_val, tr.state.best_step, tr.run_dir / "checkpoints",
                 f"wall {hms(stats.wall_s())}, summary {tr.run_dir / 'summary.json'}")
    return code

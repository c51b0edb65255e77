"""The epoch loop around :class:`geosem.train.loop.Trainer`: progress, logs, stops and exits.

``fit`` returns the process exit status: 0 when the run reached its last step (or
``stop_at_step``), 130 / 143 after SIGINT / SIGTERM (a checkpoint was saved first). A run that
hits ``train.max_bad_steps`` or any other error logs where it stopped and raises.
"""

from __future__ import annotations

import faulthandler
import signal
import time

from tqdm.contrib.logging import logging_redirect_tqdm

from geosem.exits import shutdown_loader_iter
from geosem.train.build import seed_train_loader
from geosem.train.loop import STOP_CODES, BadStepLimit, Trainer
from geosem.train.runlog import LOG


class _Meter:
    """Sums over the steps since the last scalar log."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.n, self.terms, self.data_s, self.compute_s, self.t0 = 0, {}, 0.0, 0.0, time.perf_counter()

    def add(self, terms: dict, data_s: float, compute_s: float):
        self.n += 1
        self.data_s += data_s
        self.compute_s += compute_s
        for k, v in terms.items():
            self.terms[k] = self.terms.get(k, 0.0) + v


def _scalars(tr: Trainer, m: _Meter) -> dict[str, float]:
    from devices import memory_stats

    wall = max(time.perf_counter() - m.t0, 1e-9)
    out = {f"train/loss/{k}": v / m.n for k, v in m.terms.items()}
    out.update({"train/lr": tr.scheduler.get_last_lr()[0], "train/bad_steps_total": tr.state.bad_total,
                "perf/samples_per_s": m.n * tr.plan.global_batch / wall,
                "perf/step_data_s": m.data_s / m.n, "perf/step_compute_s": m.compute_s / m.n})
    mem = memory_stats(tr.acc.device)
    out["perf/mem_allocated_mib"] = mem["allocated_bytes"] / 2**20
    out["perf/mem_peak_mib"] = mem["peak_bytes"] / 2**20
    return out


def step_line(step: int, total: int, values: dict[str, float]) -> str:
    """The ``train.log`` line of a scalar log: every loss term, lr, samples/s, step time split."""
    terms = " ".join(f"{k[len('train/loss/'):]}={v:.4g}" for k, v in sorted(values.items())
                     if k.startswith("train/loss/"))
    return (f"step {step}/{total} loss {terms} lr={values['train/lr']:.3g} "
            f"samples/s={values['perf/samples_per_s']:.2f} data={values['perf/step_data_s']:.3f}s "
            f"compute={values['perf/step_compute_s']:.3f}s")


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


def _after_step(tr: Trainer, meter: _Meter, bar, terms: dict, end_of_epoch: bool,
                bad: list[str] = ()) -> None:
    s, t = tr.state, tr.cfg.train
    if meter.n and (_due(s.global_step, t.log_every) or s.global_step == tr.total_steps):
        values = _scalars(tr, meter)
        tr.tb.scalars(values, s.global_step)
        LOG.info("%s", step_line(s.global_step, tr.total_steps, values))
        if bar is not None:
            bar.set_postfix(loss=f"{values.get('train/loss/total', float('nan')):.4f}",
                            samples_s=f"{values['perf/samples_per_s']:.1f}")
        meter.reset()
    if _due(s.global_step, t.image_every) and tr.acc.is_main_process:
        _log_images(tr, s.global_step, list(bad))
    validate = t.val_every >= 0 and (_due(s.global_step, t.val_every) or (t.val_every == 0 and end_of_epoch))
    if validate:
        tr._validate_and_save()
    elif _due(s.global_step, t.ckpt_every):
        tr.save()


def _run_epochs(tr: Trainer, bar) -> int:
    meter = _Meter()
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
                meter.add(terms, data_s, compute_s)
            end = s.step_in_epoch == tr.steps_per_epoch
            if end:
                s.epoch, s.step_in_epoch = s.epoch + 1, 0
            if bar is not None:
                bar.update(1)
            _after_step(tr, meter, bar, terms, end, bad)
            if stop:
                return _stop(tr, tr.stop_signal or signal.SIGTERM)
            if tr.stop_at_step and s.global_step >= tr.stop_at_step:
                tr.save()
                return 0
        it = tr._train_iter = None  # ends this epoch's workers (as `del it` did)
    if tr.state.last_checkpoint.rsplit("_", 1)[-1] != f"{s.global_step:08d}":
        tr.save()
    return 0


def _stop(tr: Trainer, signum: int) -> int:
    path = tr.save()
    LOG.warning("stopped by %s at step %d; checkpoint %s; continue with --resume auto",
                signal.Signals(signum).name, tr.state.global_step, path)
    return STOP_CODES.get(signum, 1)


def _check_some_step_counted(tr: Trainer, ran: int, bad: int) -> None:
    """A run whose every step was skipped as non-finite learned nothing: BadStepLimit (exit 1),
    not a success (label offsets outside the tile did exactly that)."""
    if ran > 0 and bad == ran:
        raise BadStepLimit(f"every one of the {ran} steps of this run was skipped (non-finite loss or "
                           f"gradient; train.max_bad_steps={tr.cfg.train.max_bad_steps} was never reached): "
                           f"nothing was learned; check the data (geosem check-data --targets) and the "
                           f"learning rate")


def fit(tr: Trainer) -> int:
    if tr.acc.is_main_process:
        faulthandler.enable(open(tr.run_dir / "faults.log", "a"))  # noqa: SIM115 (lives as long as the run)
    old = tr._install_signals()
    bar = _progress(tr)
    first_step, first_bad = tr.state.global_step, tr.state.bad_total
    try:
        with logging_redirect_tqdm(loggers=[LOG]):  # log lines print above the bar, not inside it
            code = _run_epochs(tr, bar)
        _check_some_step_counted(tr, tr.state.global_step - first_step, tr.state.bad_total - first_bad)
    except Exception as e:
        LOG.error("training failed at step %d (epoch %d): %s: %s; last checkpoint: %s", tr.state.global_step,
                  tr.state.epoch, type(e).__name__, e, tr.state.last_checkpoint or "none")
        raise
    finally:
        shutdown_loader_iter(getattr(tr, "_train_iter", None))  # an error must not leave workers alive
        tr._train_iter = None
        if bar is not None:
            bar.close()
        tr.tb.close()
        for s, h in old.items():
            signal.signal(s, h)
    if code == 0:
        LOG.info("finished at step %d; best validation %.3f m at step %d; checkpoints under %s",
                 tr.state.global_step, tr.state.best_val, tr.state.best_step, tr.run_dir / "checkpoints")
    return code

"""``geosem train``: train a model from a config, on one process or under accelerate / torchrun."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

HELP = "train a model (one process, or under accelerate launch / torchrun)"


def add_arguments(p) -> None:
    p.add_argument("--config", required=True,
                   help="a shipped config name (tiny, demo, vigor_cross_unknown_gs_fg2, ...) or a YAML file")
    p.add_argument("--run-dir", default=None, help="run directory (default: <run.out_dir>/<run.name>)")
    p.add_argument("--resume", default=None, metavar="auto|PATH",
                   help="auto: continue the latest checkpoint of the run dir (or start if none); "
                        "PATH: a checkpoint folder (<run>/checkpoints/step_<N>)")
    p.add_argument("--extend", action="store_true",
                   help="with --resume: allow a larger train.max_steps / train.epochs than the checkpoint's "
                        "(constant LR schedule only; logged)")
    p.add_argument("--stop-at-step", type=int, default=0,
                   help="debugging: save a checkpoint and exit after this optimizer step")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides, full keys (train.lr=3e-4)")


def resolve_run_dir(cfg, run_dir: str | None) -> Path:
    return Path(run_dir) if run_dir else Path(cfg.run.out_dir) / cfg.run.name


def resolve_resume(run_dir: Path, resume: str | None, need_rng: bool = False
                   ) -> tuple[Path | None, list[str]]:
    """The checkpoint to resume (None: start) and the damaged newer ones ``--resume auto`` skipped."""
    from geosem.train.checkpoint import CheckpointError, find_resumable, latest_checkpoint

    if resume is None:
        found = latest_checkpoint(run_dir)
        if found is not None:
            raise ValueError(f"run directory {run_dir} already has checkpoints (latest {found.name}); "
                             f"pass --resume auto to continue it or choose another --run-dir")
        return None, []
    if resume == "auto":
        return find_resumable(run_dir, 0, need_rng)
    path = Path(resume)
    if not path.is_dir():
        raise CheckpointError(f"--resume {resume}: no such checkpoint folder")
    return path, []


def check_writable(run_dir: Path) -> None:
    """Pre-flight: create, fsync and remove a probe file in the run dir and in ``checkpoints/``,
    so an unwritable folder stops the run before step 1 rather than at its first save. Every
    process runs it; the probe is named ``<host>-<pid>-<rank>``."""
    import os

    from geosem.train.ranks import host_tag

    for folder in (run_dir, run_dir / "checkpoints"):
        probe = folder / f".write_probe-{host_tag()}"  # <host>-<pid>-<rank>: unique across nodes
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
            try:
                os.write(fd, b"probe")
                os.fsync(fd)
            finally:
                os.close(fd)
            probe.unlink()
        except OSError as e:
            raise RunDirError(f"cannot write into {folder} ({e.strerror or e}); the run needs a writable run "
                              f"dir and checkpoints/ folder (check permissions, quota and free space)") from e


class RunDirError(OSError):
    """The run directory cannot be written (message: which folder and why)."""


def _clean_leftovers(run_dir: Path) -> list[str]:
    """Temporary folders of interrupted saves (this process holds the run-dir lock, so no live
    writer owns them); a checkpoint caught between its two renames is put back."""
    from geosem.train.checkpoint import CheckpointWriter

    class _Main:
        is_main_process, process_index, num_processes = True, 0, 1

    return CheckpointWriter(run_dir, _Main(), 0).clean_leftovers()


def _set_aside_newer(run_dir: Path, ckpt: Path | None) -> list[tuple[str, str]]:
    """Rename the damaged checkpoints newer than the one resumed to ``.step_<N>.damaged-<tag>``:
    left in place they would count towards ``train.keep_last`` and rotate good ones away."""
    import os

    from geosem.train.checkpoint import STEP_RE, list_checkpoints, process_tag

    floor = int(STEP_RE.match(ckpt.name).group(1)) if ckpt is not None and STEP_RE.match(ckpt.name) else -1
    moved = []
    for p in list_checkpoints(run_dir / "checkpoints"):
        if int(STEP_RE.match(p.name).group(1)) > floor:
            dest = p.with_name(f".{p.name}.damaged-{process_tag()}")
            os.replace(p, dest)
            moved.append((p.name, dest.name))
    return moved


def _repair_best(run_dir: Path, ckpt: Path) -> str | None:
    """``best/`` made a verified copy of the best step the resumed ``trainer.json`` names
    (a kill inside the copy left it missing or stale); what was done, or why it could not be."""
    from geosem.train.checkpoint import CheckpointError, best_step_of, repair_best

    try:
        return repair_best(run_dir, best_step_of(ckpt))
    except CheckpointError as e:
        return f"the best checkpoint could not be restored: {e}"


def _check_resumed_config(ckpt: Path, cfg, extend: bool) -> list[str]:
    from geosem.train.checkpoint import CheckpointError
    from geosem.train.state import check_resume_config

    try:
        saved = (ckpt / "config.yaml").read_text()
    except OSError as e:
        raise CheckpointError(f"{ckpt / 'config.yaml'}: unreadable ({e})") from e
    return check_resume_config(saved, cfg, ckpt, extend=extend)


def ensure_encoder(cfg) -> None:
    """Pretrain the frozen ``cnn_circ`` into ``model.encoder.path`` when the config asks for it
    (``model.encoder.pretrain_steps > 0``); a no-op when it is there with the same settings."""
    enc = cfg.model.encoder
    if str(enc.name) != "cnn_circ" or int(enc.pretrain_steps) <= 0:
        return
    if not str(enc.path):
        raise ValueError("model.encoder.pretrain_steps > 0 needs model.encoder.path "
                         "(where to write the encoder)")
    from devices import dist_env

    if not dist_env().is_main:
        if not (Path(str(enc.path)) / "encoder.safetensors").is_file():
            raise FileNotFoundError(f"model.encoder.path {enc.path} has no encoder.safetensors; run "
                                    "`geosem pretrain-encoder` before a multi-process launch")
        return
    from geosem.models.pretrain import pretrain

    pretrain(cfg, Path(str(enc.path)), steps=int(enc.pretrain_steps), batch=int(enc.pretrain_batch),
             seed=int(enc.init_seed), log=lambda m: print(m, file=sys.stderr))


DEFAULT_CACHE = "data_cache"  # the only folder (under the working directory) a run generates data into


def under_default_cache(root: str | Path) -> bool:
    """Whether ``root`` lies inside ``./data_cache/`` (symbolic links are not followed)."""
    import os

    cache = os.path.abspath(DEFAULT_CACHE)
    return os.path.abspath(root).startswith(cache + os.sep)


def check_data_root(cfg) -> None:
    """Pre-flight, before anything is written: a ``data.root`` that does not exist is an error
    naming the key, unless it is a synthetic preset's place under the default cache (which
    :func:`ensure_synthetic` then generates). A typo'd path never becomes a generated data set."""
    preset, root = cfg.data.synth_preset, Path(cfg.data.root)
    if cfg.data.dataset == "toy" or root.exists() or (preset and under_default_cache(root)):
        return
    hint = (f"; the synthetic '{preset}' set is generated on first use only under ./{DEFAULT_CACHE}/ "
            f"(run geosem synth --preset {preset} --out {root.parent} to make it there)" if preset else "")
    raise FileNotFoundError(f"data.root={cfg.data.root}: no such folder{hint}")


def ensure_synthetic(cfg) -> None:
    """Generate ``data.synth_preset`` under the dataset root's parent when the root is absent and
    lies under the default cache (:func:`check_data_root` refuses any other missing root)."""
    preset, root = cfg.data.synth_preset, Path(cfg.data.root)
    if not preset or cfg.data.dataset == "toy":
        return
    from devices import dist_env
    from geosem.data.synth.generate import incomplete_reason

    unfinished = incomplete_reason(root) if root.exists() else None  # an interrupted generation
    if root.exists() and unfinished is None:
        _check_synth_seed(cfg, root)
        _ensure_teacher_like(cfg)
        return
    check_data_root(cfg)  # a missing root outside ./data_cache/ is refused, never generated
    if not dist_env().is_main:
        why = unfinished or f"data.root {root} does not exist"
        raise FileNotFoundError(f"{why}; generate it first (geosem synth --preset {preset} --out "
                                f"{root.parent}) before a multi-process launch")
    if unfinished:
        print(f"{unfinished}; regenerating it", file=sys.stderr)
    try:
        from geosem.data.synth import generate
    except ImportError as e:
        raise FileNotFoundError(f"data.root {root} does not exist and the synthetic generator "
                                f"(geosem.data.synth.generate) is not available to make it") from e

    print(f"generating the '{preset}' synthetic data set under {root.parent} ...", file=sys.stderr)
    sets = {"datasets": ("dressd",)} if cfg.data.dataset == "dressd" else {}  # DReSS-D only on request
    generate(preset, root.parent, seed=int(cfg.data.synth_seed), **sets)
    _ensure_teacher_like(cfg)


def _check_synth_seed(cfg, root: Path) -> None:
    """A generated set whose ``synth_info.json`` records another world seed is refused."""
    info_path = root.parent / "synth_info.json"
    if not info_path.is_file():
        return
    info = json.loads(info_path.read_text())
    want = int(cfg.data.synth_seed)
    if info.get("preset") == cfg.data.synth_preset and int(info.get("seed", want)) != want:
        raise ValueError(
            f"{info_path}: the '{info['preset']}' set there was generated with seed {info['seed']}, but "
            f"data.synth_seed={want}; regenerate it (geosem synth --preset {info['preset']} --out "
            f"{root.parent} --seed {want} --force) or set data.synth_seed"
        )


def _ensure_teacher_like(cfg) -> None:
    """``data.synthetic_targets: teacher_like``: derive them once (main process) if absent or stale."""
    if str(cfg.data.synthetic_targets) == "exact":
        return
    from devices import dist_env
    from geosem.data.synth import teacher_like

    if dist_env().is_main:
        teacher_like.ensure(cfg)
    elif not cfg.data.targets_dir and not teacher_like.is_current(Path(cfg.data.root), cfg.data.teacher_like):
        raise FileNotFoundError(f"teacher-like targets under {cfg.data.root} are missing or stale; derive "
                                "them first (geosem synth ... --teacher-like) before a multi-process launch")


def check_world_size(cfg) -> None:
    """The global batch splits over this launch's processes (ValueError listing the valid
    choices); run before the lock and before anything is written."""
    from devices import dist_env
    from geosem.train.batching import resolve_batch

    resolve_batch(int(cfg.train.global_batch), int(cfg.train.per_device_batch), dist_env().world_size)


def train_main(cfg, run_dir: Path, resume: str | None, stop_at_step: int = 0, extend: bool = False) -> int:
    """Check the world size, lock the run dir, pick and check the checkpoint (on rank 0, shared
    with the others), and only then write into the run dir."""
    from devices import dist_env, resolve_device
    from geosem.train.runlock import RunLock

    resolve_device(str(cfg.run.device))  # fail fast (DeviceUnavailable) before the lock and the data
    check_world_size(cfg)  # a world size the global batch cannot split: refused before any write
    check_data_root(cfg)  # a missing data.root stops the run before anything is written
    run_dir = Path(run_dir)
    fresh, failed_start = not run_dir.exists(), False  # a failed start removes a run dir it made
    lock = None
    if dist_env().is_main:
        try:
            lock = RunLock(run_dir, doing="training (geosem train)").acquire()
        except PermissionError as e:
            raise RunDirError(f"cannot write into {run_dir} ({e.strerror}); the run needs a writable "
                              f"run dir") from e
    try:
        return _train_locked(cfg, run_dir, resume, stop_at_step, extend, lock)
    except BaseException as e:
        failed_start = bool(getattr(e, "failed_start", False))
        raise
    finally:
        if lock is not None:
            lock.release()
        if fresh and failed_start and lock is not None:
            import shutil

            shutil.rmtree(run_dir, ignore_errors=True)


def _log_failed_start(e: BaseException) -> None:
    """The error of a start that failed after it began writing the run's ``train.log`` goes into
    that log (stderr gets it from the caller); a start refused by its checks wrote nothing and
    writes nothing."""
    import logging

    from geosem.train.runlog import LOG

    record = LOG.makeRecord(LOG.name, logging.ERROR, __file__, 0, "failed to start: %s: %s",
                            (type(e).__name__, e), None)
    for handler in LOG.handlers:
        if isinstance(handler, logging.FileHandler):
            handler.handle(record)


class _HeldRecords(logging.Handler):
    """Keeps the log records of the start, printed on stderr before the run dir may be written,
    and writes them into ``train.log`` once it is opened (:meth:`replay`)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def replay(self, log: logging.Logger) -> None:
        for h in log.handlers:
            if isinstance(h, logging.FileHandler):
                for r in self.records:
                    h.handle(r)
        self.records = []


def _train_locked(cfg, run_dir: Path, resume, stop_at_step: int, extend: bool, lock) -> int:
    """Check, write the run's files, build the trainer, train. An error before the first step is
    a failed start: written into ``train.log`` when the run had begun writing it, and marked
    (``failed_start``) for :func:`train_main`, which removes a run dir it created."""
    try:
        trainer = _start(cfg, run_dir, resume, stop_at_step, extend, lock)
    except BaseException as e:
        _log_failed_start(e)
        e.failed_start = True
        raise
    from geosem.train.fit import fit

    return fit(trainer)


def _choose_checkpoint(cfg, run_dir: Path, resume, extend: bool, lock):
    """Rank 0: clean leftovers, choose the checkpoint, check its config, set damaged newer ones
    aside; ``(checkpoint, cleaned, skipped, moved, extended)``, shared with every rank."""
    cleaned = _clean_leftovers(run_dir) if lock is not None else []  # before choosing a checkpoint
    ckpt, skipped = resolve_resume(run_dir, resume, need_rng=bool(cfg.run.deterministic))
    extended = _check_resumed_config(ckpt, cfg, extend) if ckpt is not None else []
    check_writable(run_dir)
    moved = _set_aside_newer(run_dir, ckpt) if skipped and lock is not None else []
    return ckpt, cleaned, skipped, moved, extended


def _start(cfg, run_dir: Path, resume, stop_at_step: int, extend: bool, lock):
    from devices import dist_env
    from geosem.train.runlog import LOG, setup_text_log

    setup_text_log(run_dir, dist_env().is_main, to_file=False)  # nothing is written into the run dir yet
    held = _HeldRecords()  # ... so the log lines until then go into train.log afterwards
    LOG.addHandler(held)
    try:
        return _start_held(cfg, run_dir, resume, stop_at_step, extend, lock, held)
    finally:
        LOG.removeHandler(held)


def _start_held(cfg, run_dir: Path, resume, stop_at_step: int, extend: bool, lock, held):
    from devices import dist_env
    from geosem.config import save_resolved
    from geosem.train.build import apply_threads, start_processes
    from geosem.train.loop import Trainer
    from geosem.train.ranks import check_shared_dir, on_main
    from geosem.train.runlock import describe
    from geosem.train.runlog import LOG, setup_text_log, write_environment

    is_main = dist_env().is_main
    start_processes(cfg, quiet=True)  # the process group, so that rank 0 decides for all
    ckpt, cleaned, skipped, moved, extended = on_main(
        lambda: _choose_checkpoint(cfg, run_dir, resume, extend, lock))
    if not is_main:
        check_writable(run_dir)
    check_shared_dir(run_dir)
    apply_threads(cfg)  # before env.json: its machine fingerprint records the threads
    ensure_synthetic(cfg)
    ensure_encoder(cfg)
    # built (and the checkpoint loaded) before the run dir is written: a refused resume writes nothing
    trainer = Trainer(cfg, run_dir, resume=ckpt, stop_at_step=stop_at_step, extend=extend)
    best_note = _repair_best(run_dir, ckpt) if ckpt is not None and lock is not None else None
    if is_main:
        save_resolved(cfg, run_dir)
        write_environment(run_dir, str(cfg.run.device))
    setup_text_log(run_dir, is_main)
    held.replay(LOG)
    if lock is not None and lock.stale:
        LOG.warning("took over the stale lock of %s (that process is gone)", describe(lock.stale))
    for what in cleaned:
        LOG.warning("interrupted save of an earlier run: %s", what)
    for why in skipped:
        LOG.warning("--resume auto: skipped a damaged checkpoint: %s", why)
    for old, new in moved:
        LOG.warning("moved the damaged %s aside to %s (kept for inspection, out of the rotation)", old, new)
    if best_note:
        LOG.warning("%s", best_note)
    for change in extended:
        LOG.warning("--extend: the run goes on past its planned end: %s", change)
    if resume == "auto" and ckpt is None:
        LOG.info("--resume auto: no checkpoint in %s, starting from scratch", run_dir)
    LOG.info("run directory %s (TensorBoard: tensorboard --logdir %s)", run_dir, run_dir / "tb")
    return trainer


def run(args) -> int:
    from devices import DeviceUnavailable
    from geosem.config import ConfigError, load_config, print_config
    from geosem.train.loop import BadStepLimit
    from geosem.train.runlock import RunDirLocked

    try:
        cfg = load_config(args.config, args.overrides)
        if args.print_config:
            print_config(cfg)
            return 0
        return train_main(cfg, resolve_run_dir(cfg, args.run_dir), args.resume, args.stop_at_step,
                          args.extend)
    except (ConfigError, ValueError, OSError, BadStepLimit, RunDirLocked, DeviceUnavailable) as e:
        print(f"geosem train: error: {e}", file=sys.stderr)
        return 1 if isinstance(e, BadStepLimit) else 2
    except RuntimeError as e:  # a collective that timed out: a peer hung (run.dist_timeout_s)
        if not is_dist_timeout(e):
            raise
        from devices import dist_env

        print(f"geosem train: error: rank {dist_env().rank}: a collective operation waited longer than "
              f"run.dist_timeout_s for a peer process (hung, stopped or dead); this rank stops, and the "
              f"launcher ends the others ({type(e).__name__}: {str(e).splitlines()[0][:300]})",
              file=sys.stderr)
        return 3


def is_dist_timeout(e: BaseException) -> bool:
    """A process-group timeout (gloo: "Timed out waiting ...", NCCL / HCCL watchdog timeouts)."""
    import torch.distributed as dist

    text = str(e).lower()
    return dist.is_available() and dist.is_initialized() and ("timed out" in text or "timeout" in text)

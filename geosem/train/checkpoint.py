"""Run checkpoints: atomic, pickle-free, complete enough for an exact resume.

A checkpoint is a folder ``<run>/checkpoints/step_<N>/`` holding

- ``model.safetensors``: the trainable weights only (``model.trainable_state_dict()``); the
  frozen encoder is referenced by its config path (``model.encoder.path``), not copied;
- ``optimizer.{safetensors,json}``, the optimizer state (tensors + JSON skeleton);
- ``trainer.json``: data position (epoch, step within epoch), global step, scheduler state,
  bad-step counters, best validation figure, batch plan;
- ``rng_rank<r>.{safetensors,json}``: python / numpy / torch / device RNG states of process r;
- ``config.yaml``: the resolved config (compared on resume);
- under DeepSpeed, ``deepspeed/``: the engine's sharded checkpoint (:mod:`geosem.train.zero`;
  ``optimizer.*`` is then empty: the optimizer state is in the shards).
- ``checksums.json``: the SHA-256 of every other file, written last; :func:`load_checkpoint`
  (resume, eval) verifies it, so a flipped byte makes the folder damaged (skipped and set aside
  by ``--resume auto``, refused by an explicit path) instead of silently loading.

It is written into a hidden temporary folder named after this host and process (two writers
never share one), every file fsynced, then renamed into place (``os.replace``), so a kill during
a save leaves the previous checkpoint intact and the partial one invisible; the next writer of
the run dir (which holds its lock, :mod:`geosem.train.runlock`) removes such leftovers.
``best/`` is a full copy (its own inodes: damage to a ``step_*`` file never reaches it) of the
checkpoint chosen by validation; only the last ``keep_last`` ``step_*`` folders are kept, plus
the ones passed as ``protect`` (the last good checkpoint) and the step ``trainer.json`` names as
best until ``best/`` holds a verified copy of it. A kill inside the copy into ``best/`` is
repaired by :func:`repair_best` (called on resume and before eval or the study pick "best"):
``best/`` is checked against the newest ``trainer.json``'s ``best_step`` and re-copied from that
step when missing, of another step or damaged.

:func:`load_checkpoint` raises :class:`CheckpointError` naming the folder, the file and what
is wrong with it; :func:`find_resumable` walks back from the newest checkpoint to the newest one
that loads, reporting the ones it skipped.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from geosem.train.serialize import fsync_dir, join_state, replace_dir, save_state, write_json, write_tensors

STEP_RE = re.compile(r"^step_(\d{8})$")
ENGINE_TAG = "zero"  # the DeepSpeed engine checkpoint's tag (folder under <step>/deepspeed/)
SHARED_FILES = ("model.safetensors", "optimizer.json", "optimizer.safetensors", "config.yaml", "trainer.json")
CHECKSUMS = "checksums.json"


class CheckpointError(ValueError):
    """A checkpoint folder that is missing, incomplete or unreadable (the message names the file)."""


def process_tag() -> str:
    """``<host>-<pid>``: names this process's temporary files."""
    return f"{socket.gethostname()}-{os.getpid()}"


def step_dir(root: Path, step: int) -> Path:
    return root / f"step_{step:08d}"


def list_checkpoints(root: Path) -> list[Path]:
    """Complete checkpoints under ``root``, oldest first."""
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and STEP_RE.match(p.name)]
    return sorted(found, key=lambda p: int(STEP_RE.match(p.name).group(1)))


def latest_checkpoint(run_dir: Path) -> Path | None:
    ckpts = list_checkpoints(Path(run_dir) / "checkpoints")
    return ckpts[-1] if ckpts else None


def capture_rng() -> dict[str, Any]:
    """Every RNG state of this process (``devices.rng_state``: tensors + JSON values)."""
    from devices import rng_state

    return rng_state()


def restore_rng(state: dict[str, Any]) -> None:
    from devices import set_rng_state

    set_rng_state(state)


class CheckpointWriter:
    """Collective save: every process calls :meth:`save`; rank 0 writes the shared files."""

    def __init__(self, run_dir: Path, accelerator, keep_last: int, engine=None):
        self.root = Path(run_dir) / "checkpoints"
        self.acc, self.keep_last = accelerator, keep_last
        self.engine = engine  # a DeepSpeed engine: its sharded checkpoint goes into <step>/deepspeed/
        self.tag = _shared_tag(accelerator)

    def save(self, step: int, model_sd: dict, optim_sd: dict, trainer: dict, config_yaml: str,
             encoder_path: str = "", protect: tuple[Path, ...] = ()) -> Path:
        final = step_dir(self.root, step)
        tmp = self.root / f".{final.name}.tmp-{self.tag}"
        if self.acc.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        self.acc.wait_for_everyone()
        save_state(tmp, f"rng_rank{self.acc.process_index}", capture_rng())
        if self.engine is not None:  # collective: every process writes its ZeRO shard (geosem.train.zero)
            self.engine.save_checkpoint(str(tmp / "deepspeed"), tag=ENGINE_TAG, save_latest=True,
                                        exclude_frozen_parameters=True)
        if self.acc.is_main_process:
            self._write_shared(tmp, model_sd, optim_sd, trainer, config_yaml, encoder_path)
        self.acc.wait_for_everyone()
        if self.acc.is_main_process:
            self._commit(tmp, final, protect)
        self.acc.wait_for_everyone()
        return final

    def _write_shared(self, tmp: Path, model_sd, optim_sd, trainer, config_yaml, encoder_path):
        meta = {"format": "geosem-checkpoint-1", "frozen_encoder_path": encoder_path}
        write_tensors(tmp / "model.safetensors", {k: v.detach().cpu() for k, v in model_sd.items()}, meta)
        save_state(tmp, "optimizer", optim_sd)
        (tmp / "config.yaml").write_text(config_yaml)
        write_json(tmp / "trainer.json", trainer)  # written last

    def _commit(self, tmp: Path, final: Path, protect: tuple[Path, ...] = ()) -> None:
        write_checksums(tmp)  # last: covers every rank's files
        fsync_dir(tmp)
        _replace_dir(tmp, final, self.tag)
        fsync_dir(self.root)
        if self.keep_last > 0:
            keep = {Path(p).name for p in protect if p}
            best_step = best_step_of(final)
            if best_step >= 0 and best_problem(self.root, best_step, deep=False) is not None:
                keep.add(step_dir(self.root, best_step).name)  # until best/ holds a copy of it
            for stale in list_checkpoints(self.root)[:-self.keep_last]:
                if stale.name not in keep:
                    shutil.rmtree(stale, ignore_errors=True)

    def mark_best(self, ckpt: Path) -> Path:
        """Copy ``ckpt`` to ``best/`` (main process only; others return at once).

        A copy, not hard links: ``best/`` must not share an inode with a folder that rotates or
        that a later fault could truncate.
        """
        if not self.acc.is_main_process:
            return self.root / "best"
        return copy_to_best(self.root, Path(ckpt), self.tag)

    def clean_leftovers(self) -> list[str]:
        """Remove the temporary folders of interrupted saves (call while holding the run-dir lock);
        put back a checkpoint whose replacement was interrupted between its two renames."""
        done: list[str] = []
        if not self.acc.is_main_process or not self.root.is_dir():
            return done
        for p in sorted(self.root.iterdir()):
            m = re.match(r"^\.(step_\d{8}|best)\.(tmp|old)(-.*)?$", p.name)
            if not m:
                continue
            target = self.root / m.group(1)
            if m.group(2) == "old" and not target.exists() and (p / "trainer.json").is_file():
                os.replace(p, target)
                done.append(f"restored {target.name} from {p.name}")
            else:
                shutil.rmtree(p, ignore_errors=True)
                done.append(f"removed {p.name}")
        if done:
            fsync_dir(self.root)
        return done


def copy_to_best(root: Path, ckpt: Path, tag: str) -> Path:
    """Copy the checkpoint ``ckpt`` into ``<root>/best`` (temporary folder, fsync, rename)."""
    best = root / "best"
    tmp = root / f".best.tmp-{tag}"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(ckpt, tmp, copy_function=_copy_synced)
    fsync_dir(tmp)
    _replace_dir(tmp, best, tag)
    fsync_dir(root)
    return best


# ---- content checksums ---------------------------------------------------------------------------
def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_checksums(folder: Path) -> Path:
    """``<folder>/checksums.json``: ``{"sha256": {file name: hex digest}}`` of every other file."""
    files = sorted(p.name for p in Path(folder).iterdir() if p.is_file() and p.name != CHECKSUMS)
    path = Path(folder) / CHECKSUMS
    write_json(path, {"format": "geosem-checksums-1", "sha256": {n: sha256_file(folder / n) for n in files}})
    return path


def read_checksums(folder: Path) -> dict[str, str] | None:
    """The recorded digests of ``folder`` (None for a checkpoint written before checksums)."""
    path = Path(folder) / CHECKSUMS
    if not path.is_file():
        return None
    data = _read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("sha256"), dict):
        raise CheckpointError(f"{path}: not a checksum list (expected {{\"sha256\": {{file: digest}}}})")
    return {str(k): str(v) for k, v in data["sha256"].items()}


def checksum_problems(folder: Path) -> list[str]:
    """The files of ``folder`` whose content differs from ``checksums.json`` (or are missing)."""
    try:
        want = read_checksums(folder)
    except CheckpointError as e:
        return [str(e)]
    if want is None:
        return []
    bad = []
    for name, digest in want.items():
        f = Path(folder) / name
        if not f.is_file():
            if not name.startswith("rng_rank"):  # missing RNG state: load_checkpoint's own rule
                bad.append(f"{name} missing")
        elif sha256_file(f) != digest:
            bad.append(f"{name} differs from its recorded SHA-256")
    return bad


def verify_checksums(folder: Path) -> None:
    """CheckpointError naming every damaged file of ``folder``."""
    bad = checksum_problems(folder)
    if bad:
        raise CheckpointError(f"{folder}: damaged checkpoint (content checksum): {'; '.join(bad)}")


# ---- best/ against trainer.json ------------------------------------------------------------------
def best_step_of(ckpt: Path) -> int:
    try:
        return int(json.loads((Path(ckpt) / "trainer.json").read_text()).get("best_step", -1))
    except (OSError, ValueError, TypeError, AttributeError):
        return -1


def recorded_best_step(run_dir: Path) -> tuple[int, Path | None]:
    """``(best_step, checkpoint)`` from the newest ``step_*`` with a readable ``trainer.json``
    (``(-1, None)`` when none; -1 also when the run never validated)."""
    for ck in reversed(list_checkpoints(Path(run_dir) / "checkpoints")):
        try:
            trainer = json.loads((ck / "trainer.json").read_text())
            return int(trainer.get("best_step", -1)), ck
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return -1, None


def best_problem(root: Path, step: int, deep: bool = True) -> str | None:
    """Why ``<root>/best`` is not a faithful copy of ``step_<step>`` (None when it is).

    ``deep``: also re-hash its files against its ``checksums.json``."""
    best = Path(root) / "best"
    if not (best / "trainer.json").is_file():
        return "is missing" if not best.exists() else "is incomplete (no trainer.json)"
    try:
        got = int(json.loads((best / "trainer.json").read_text())["global_step"])
    except (OSError, ValueError, KeyError, TypeError):
        return "has an unreadable trainer.json"
    if got != step:
        return f"holds step {got}"
    src = step_dir(root, step)
    try:
        mine, theirs = read_checksums(best), read_checksums(src) if src.is_dir() else None
    except CheckpointError as e:
        return f"has a damaged checksum list ({e})"
    if mine is not None and theirs is not None and mine != theirs:
        return f"differs from {src.name}"
    if deep:
        bad = checksum_problems(best)
        if bad:
            return f"is damaged ({'; '.join(bad)})"
    return None


def repair_best(run_dir: Path, best_step: int | None = None) -> str | None:
    """Make ``<run>/checkpoints/best`` a verified copy of the step ``trainer.json`` names as best
    (``best_step``: that step; default the newest ``trainer.json``'s). Returns what was done
    (None: nothing to do). Call it holding the run-dir lock. A damaged ``best/`` is set aside as
    ``.best.damaged-<host>-<pid>``. CheckpointError when the step is gone or damaged too."""
    root = Path(run_dir) / "checkpoints"
    if best_step is None:
        best_step = recorded_best_step(run_dir)[0]
    if best_step < 0:
        return None
    why = best_problem(root, best_step)
    if why is None:
        return None
    src = step_dir(root, best_step)
    if not (src / "trainer.json").is_file():
        raise CheckpointError(f"{root / 'best'} {why}, but trainer.json names step {best_step} as best and "
                              f"{src.name} is gone; evaluate a step_<N> folder explicitly")
    verify_checksums(src)
    best = root / "best"
    if best.exists() and why.startswith("is damaged"):
        os.replace(best, root / f".best.damaged-{process_tag()}")
    copy_to_best(root, src, process_tag())
    return f"{best} {why}; re-copied it from {src.name} (the best step in trainer.json)"


def best_for_reading(run_dir: Path, log=None) -> Path | None:
    """The folder holding the run's best checkpoint, verified (None: the run never validated).

    ``best/`` after :func:`repair_best` when the run dir can be locked (or this process holds
    its lock); while another process trains it (or it is read-only), ``step_<best_step>`` itself
    when ``best/`` is not a faithful copy of it. CheckpointError when neither holds it."""
    from geosem.train.runlock import RunDirLocked, RunLock, holds_lock

    run_dir = Path(run_dir)
    root = run_dir / "checkpoints"
    step, _ = recorded_best_step(run_dir)
    if step < 0:
        return None
    lock = None
    try:
        if not holds_lock(run_dir):
            lock = RunLock(run_dir).acquire()
        done = repair_best(run_dir, step)
        if done and log is not None:
            log.warning("%s", done)
        return root / "best"
    except (RunDirLocked, OSError) as e:  # another process trains it, or a read-only run dir
        why = best_problem(root, step)
        if why is None:
            return root / "best"
        src = step_dir(root, step)
        if not (src / "trainer.json").is_file():
            raise CheckpointError(f"{root / 'best'} {why} and {src.name} (the best step in trainer.json) is "
                                  f"gone; cannot repair it now ({e})") from None
        if log is not None:
            log.warning("%s %s; reading %s (the best step in trainer.json) instead (%s)", root / "best", why,
                        src, e)
        return src
    finally:
        if lock is not None:
            lock.release()


def _shared_tag(accelerator) -> str:
    """The main process's :func:`process_tag`, on every process (they write into one folder)."""
    tag = process_tag()
    if getattr(accelerator, "num_processes", 1) > 1:
        from accelerate.utils import broadcast_object_list

        tag = broadcast_object_list([tag])[0]
    return tag


def _replace_dir(tmp: Path, final: Path, tag: str) -> None:
    """Rename ``tmp`` to ``final``; an existing ``final`` is moved aside first and then removed."""
    replace_dir(tmp, final, tag)


def _copy_synced(src: str, dst: str) -> None:
    shutil.copy2(src, dst)
    fd = os.open(dst, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path}: unreadable JSON ({type(e).__name__}: {e})") from e


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except Exception as e:  # safetensors raises SafetensorError / OSError / ValueError
        raise CheckpointError(f"{path}: unreadable safetensors file, truncated or damaged "
                              f"({type(e).__name__}: {e})") from e


def _read_state(folder: Path, name: str) -> Any:
    """:func:`geosem.train.serialize.load_state` with errors naming the damaged file."""
    skeleton = _read_json(folder / f"{name}.json")
    tensors = read_tensors(folder / f"{name}.safetensors")
    try:
        return join_state(skeleton, tensors)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{folder / name}.{{json,safetensors}} do not match "
                              f"({type(e).__name__}: {e})") from e


def load_checkpoint(path: Path, rank: int = 0) -> dict[str, Any]:
    """Read a checkpoint folder (no pickle). Returns model / optimizer / trainer / rng / config.

    Raises :class:`CheckpointError` (a ValueError) naming the file for a missing folder, a
    missing file, a truncated safetensors file or broken JSON. ``rng`` is None when the folder
    has no RNG state (the caller decides whether that is acceptable).
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: no such checkpoint folder")
    missing = [f for f in SHARED_FILES if not (path / f).is_file()]
    if missing:
        raise CheckpointError(f"{path} is not a complete checkpoint: missing {', '.join(missing)} "
                              f"(expected a <run>/checkpoints/step_<N> folder written by geosem train)")
    try:
        out = {"path": path, "model": read_tensors(path / "model.safetensors"),
               "trainer": _read_json(path / "trainer.json"),
               "config_yaml": (path / "config.yaml").read_text()}
        out["optimizer"] = _read_state(path, "optimizer")
        rng_name = f"rng_rank{rank}" if (path / f"rng_rank{rank}.json").is_file() else "rng_rank0"
        has_rng = (path / f"{rng_name}.json").is_file() and (path / f"{rng_name}.safetensors").is_file()
        out["rng"] = _read_state(path, rng_name) if has_rng else None
    except CheckpointError:
        raise
    except Exception as e:  # a damaged optimizer / RNG file: name it
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(out["trainer"], dict) or "global_step" not in out["trainer"]:
        raise CheckpointError(f"{path / 'trainer.json'}: no global_step; not a geosem trainer state")
    verify_checksums(path)  # files that read but changed (a flipped byte) are damaged too
    out["rng_is_own"] = rng_name == f"rng_rank{rank}"
    return out


def find_resumable(run_dir: Path, rank: int = 0, need_rng: bool = False
                   ) -> tuple[Path | None, list[str]]:
    """The newest checkpoint of ``run_dir`` that loads, and ``"<folder>: <why>"`` for each newer
    one that does not (``need_rng``: one without this process's RNG state does not count).

    Raises :class:`CheckpointError` listing every reason when checkpoints exist but none loads.
    """
    skipped: list[str] = []
    ckpts = list_checkpoints(Path(run_dir) / "checkpoints")
    for path in reversed(ckpts):
        try:
            ck = load_checkpoint(path, rank)
            if need_rng and ck["rng"] is None:
                raise CheckpointError(f"{path}: no RNG state (rng_rank{rank}.*), needed by run.deterministic")
        except CheckpointError as e:
            skipped.append(str(e))
            continue
        return path, skipped
    if skipped:
        raise CheckpointError(f"no checkpoint of {run_dir} can be resumed:\n  " + "\n  ".join(skipped)
                              + "\nremove the damaged folders or start a new --run-dir")
    return None, skipped


def check_weights_fit(model: torch.nn.Module, path: Path) -> None:
    """CheckpointError unless the weights in ``path`` (names and shapes, read from the safetensors
    header: no tensor is loaded) fit ``model`` as :func:`load_model_weights` requires."""
    import logging

    from safetensors.torch import load_file

    from geosem.models.legacy import upgrade_legacy_weights

    try:
        weights = load_file(str(path))
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable safetensors file, truncated or damaged "
                              f"({type(e).__name__}: {e})") from e
    quiet = logging.getLogger("geosem.train.checkpoint.check")  # the load itself logs the upgrade
    quiet.disabled = True
    shapes = {k: tuple(v.shape) for k, v in upgrade_legacy_weights(model, weights, str(path), quiet).items()}
    own = model.state_dict()
    _check_names_shapes(model, {k: (s, own[k].shape if k in own else None) for k, s in shapes.items()},
                        str(path))


def _check_names_shapes(model: torch.nn.Module, got: dict, where: str) -> None:
    """``got``: name -> (checkpoint shape, model shape or None)."""
    unexpected = sorted(k for k, (_, mine) in got.items() if mine is None)
    if unexpected:
        raise CheckpointError(f"{where}: weights not in the model: {', '.join(unexpected[:10])} "
                              f"(was it trained with another model config?)")
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    missing = sorted(trainable - set(got))
    if missing:
        raise CheckpointError(f"{where}: trainable weights missing from the checkpoint: "
                              f"{', '.join(missing[:10])}")
    wrong = [f"{k} {tuple(s)} (model {tuple(mine)})" for k, (s, mine) in got.items()
             if tuple(s) != tuple(mine)]
    if wrong:
        raise CheckpointError(f"{where}: {len(wrong)} weights have another shape than the model's: "
                              f"{'; '.join(wrong[:5])} (was it trained with another model config?)")


def load_model_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str) -> None:
    """Load trainable weights; refuse missing or unexpected keys (frozen ones may be absent).
    Old layouts are upgraded first (:func:`geosem.models.legacy.upgrade_legacy_weights`: removed
    zero-gradient parameters are dropped, named in a log line)."""
    from geosem.models.legacy import upgrade_legacy_weights

    weights = upgrade_legacy_weights(model, weights, where)
    own = dict(model.state_dict())
    _check_names_shapes(model, {k: (v.shape, own[k].shape if k in own else None) for k, v in weights.items()},
                        where)
    model.load_state_dict(weights, strict=False)

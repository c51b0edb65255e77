"""Run checkpoints: atomic, pickle-free, complete enough for an exact resume.

A checkpoint is a folder ``<run>/checkpoints/step_<N>/`` holding

- ``model.safetensors``: the trainable weights only (``model.trainable_state_dict()``); the
  frozen encoder is referenced by its config path (``model.encoder.path``), not copied;
- ``optimizer.{safetensors,json}``, the optimizer state (tensors + JSON skeleton);
- ``trainer.json``: data position (epoch, step within epoch), global step, scheduler state,
  bad-step counters, best validation figure, batch plan;
- ``rng_rank<r>.{safetensors,json}``: python / numpy / torch / device RNG states of process r;
- ``config.yaml``: the resolved config (compared on resume).

It is written into a hidden temporary folder, every file fsynced, then renamed into place
(``os.replace``), so a kill during a save leaves the previous checkpoint intact and the partial
one invisible. ``best/`` is a hard-linked copy of the checkpoint with the lowest validation
error; only the last ``keep_last`` ``step_*`` folders are kept.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from geosem.train.serialize import fsync_dir, load_state, save_state, write_json, write_tensors

STEP_RE = re.compile(r"^step_(\d{8})$")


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

    def __init__(self, run_dir: Path, accelerator, keep_last: int):
        self.root = Path(run_dir) / "checkpoints"
        self.acc, self.keep_last = accelerator, keep_last

    def save(self, step: int, model_sd: dict, optim_sd: dict, trainer: dict, config_yaml: str,
             encoder_path: str = "") -> Path:
        final = step_dir(self.root, step)
        tmp = self.root / f".{final.name}.tmp"
        if self.acc.is_main_process:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir(parents=True)
        self.acc.wait_for_everyone()
        save_state(tmp, f"rng_rank{self.acc.process_index}", capture_rng())
        if self.acc.is_main_process:
            self._write_shared(tmp, model_sd, optim_sd, trainer, config_yaml, encoder_path)
        self.acc.wait_for_everyone()
        if self.acc.is_main_process:
            self._commit(tmp, final)
        self.acc.wait_for_everyone()
        return final

    def _write_shared(self, tmp: Path, model_sd, optim_sd, trainer, config_yaml, encoder_path):
        meta = {"format": "geosem-checkpoint-1", "frozen_encoder_path": encoder_path}
        write_tensors(tmp / "model.safetensors", {k: v.detach().cpu() for k, v in model_sd.items()}, meta)
        save_state(tmp, "optimizer", optim_sd)
        (tmp / "config.yaml").write_text(config_yaml)
        write_json(tmp / "trainer.json", trainer)  # written last

    def _commit(self, tmp: Path, final: Path) -> None:
        fsync_dir(tmp)
        if final.exists():
            old = final.with_name(f".{final.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
        fsync_dir(self.root)
        if self.keep_last > 0:
            for stale in list_checkpoints(self.root)[:-self.keep_last]:
                shutil.rmtree(stale, ignore_errors=True)

    def mark_best(self, ckpt: Path) -> Path:
        """Hard-link ``ckpt`` as ``best/`` (main process only; others return at once)."""
        best = self.root / "best"
        if not self.acc.is_main_process:
            return best
        tmp = self.root / ".best.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(ckpt, tmp, copy_function=_link_or_copy)
        fsync_dir(tmp)
        old = self.root / ".best.old"
        shutil.rmtree(old, ignore_errors=True)
        if best.exists():
            os.replace(best, old)
        os.replace(tmp, best)
        shutil.rmtree(old, ignore_errors=True)
        fsync_dir(self.root)
        return best


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def load_checkpoint(path: Path, rank: int = 0) -> dict[str, Any]:
    """Read a checkpoint folder (no pickle). Returns model / optimizer / trainer / rng / config."""
    path = Path(path)
    if not (path / "trainer.json").is_file():
        raise FileNotFoundError(f"{path} is not a complete checkpoint (no trainer.json); "
                                f"pass a step_<N> folder or --resume auto")
    out = {"path": path, "model": load_file(str(path / "model.safetensors")),
           "trainer": json.loads((path / "trainer.json").read_text()),
           "config_yaml": (path / "config.yaml").read_text()}
    if (path / "optimizer.json").is_file():
        out["optimizer"] = load_state(path, "optimizer")
    rng_name = f"rng_rank{rank}" if (path / f"rng_rank{rank}.json").is_file() else "rng_rank0"
    out["rng"] = load_state(path, rng_name) if (path / f"{rng_name}.json").is_file() else None
    out["rng_is_own"] = rng_name == f"rng_rank{rank}"
    return out


def load_model_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], where: str) -> None:
    """Load trainable weights; refuse missing or unexpected keys (frozen ones may be absent)."""
    own = dict(model.state_dict())
    unexpected = sorted(set(weights) - set(own))
    if unexpected:
        raise ValueError(f"{where}: weights not in the model: {', '.join(unexpected[:10])}")
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    missing = sorted(trainable - set(weights))
    if missing:
        raise ValueError(f"{where}: trainable weights missing from the checkpoint: {', '.join(missing[:10])}")
    model.load_state_dict(weights, strict=False)

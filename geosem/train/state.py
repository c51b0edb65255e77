"""The resumable position of a run and the config check on resume."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

# keys that may change between a run and its resume: they do not change what is computed, or
# (run.threads, eval.batch_size) only its float rounding, as resuming on another machine would
RESUME_MAY_CHANGE = (
    "run.name", "run.out_dir", "train.log_every", "train.image_every", "train.ckpt_every",
    "train.keep_last", "train.progress", "train.max_bad_steps", "data.num_workers", "eval.batch_size",
    "train.val_images", "run.threads",
    "run.dist_timeout_s",  # how long a hung peer is waited for: never changes what a step computes
)


@dataclass
class RunState:
    epoch: int = 0  # epoch of the next step
    step_in_epoch: int = 0  # optimizer steps of that epoch already taken
    global_step: int = 0  # optimizer steps taken (skipped bad steps included)
    samples_seen: int = 0
    bad_consecutive: int = 0
    bad_total: int = 0
    best_val: float = math.inf  # lowest validation mean localisation error (m)
    best_step: int = -1
    best_failed: int = 0  # failed validation solves of the best checkpoint
    processes: int = 1
    per_device: int = 0
    last_checkpoint: str = ""
    last_good_checkpoint: str = ""  # the newest checkpoint saved right after a finite step
    scheduler: dict = field(default_factory=dict)
    phase: int = 0  # train.protocol denseflow: 0 before the restart at the pose phase, 1 after
    engine: str = ""  # build.engine_description's "engine": "deepspeed" keeps its optimizer state sharded

    def to_dict(self) -> dict:
        d = asdict(self)
        d["best_val"] = None if math.isinf(self.best_val) else self.best_val
        return d

    @classmethod
    def from_dict(cls, d: dict) -> RunState:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"trainer.json: unknown keys {sorted(unknown)}; expected {sorted(known)}")
        out = cls(**d)
        out.best_val = math.inf if d.get("best_val") is None else float(d["best_val"])
        return out


def config_yaml(cfg) -> str:
    return OmegaConf.to_yaml(cfg, resolve=True)


EXTENDABLE = ("train.max_steps", "train.epochs")
# keys added to the config after runs were made, with the value that computes what the older code
# did: a checkpoint without the key resumes when the key has that value
ADDED_KEYS = {"train.protocol": "shared", "train.onecycle_pct": 0.05, "train.onecycle_steps": 0,
              "eval.sample_forward": False}


def _added_with_old_behaviour(diff: str) -> bool:
    key, _, change = diff.partition(": ")
    return key in ADDED_KEYS and change == f"'<absent>' -> {ADDED_KEYS[key]!r}"


def check_resume_config(saved_yaml: str, cfg, where: Path, extend: bool = False) -> list[str]:
    """Refuse to resume with a config that differs (beyond :data:`RESUME_MAY_CHANGE`).

    ``extend``: :data:`EXTENDABLE` keys may grow, when ``train.lr_schedule`` is ``constant``
    (a cosine decay is laid out over the planned total: a longer run would have had another
    learning rate at every step already taken). Returns those changes, for the log.
    """
    from geosem.config import config_diff
    from geosem.models.config import foreign_backend_key

    saved = OmegaConf.create(saved_yaml)
    backend = str(cfg.model.backend)
    same_backend = str(saved.model.get("backend", "fg2")) == backend
    diffs = [
        d for d in config_diff(saved, cfg)
        if d.split(":", 1)[0] not in RESUME_MAY_CHANGE
        and not (same_backend and foreign_backend_key(d.split(":", 1)[0], backend))  # unread settings
        and not _added_with_old_behaviour(d)
    ]
    grown = [d for d in diffs if d.split(":", 1)[0] in EXTENDABLE and _grows(saved, cfg, d.split(":", 1)[0])]
    if extend and grown:
        if cfg.train.lr_schedule != "constant" or str(cfg.train.get("protocol", "shared")) != "shared":
            raise ValueError(f"refusing to extend {where}: train.lr_schedule={cfg.train.lr_schedule} / "
                             f"train.protocol={cfg.train.get('protocol', 'shared')} depends on the planned "
                             f"number of steps ({', '.join(grown)}); only a constant schedule of the shared "
                             f"protocol can be extended exactly")
        diffs = [d for d in diffs if d not in grown]
    if diffs:
        hint = ("" if extend or not grown else
                "\nto train on past the planned end on purpose, pass --extend (constant LR schedule only)")
        raise ValueError(
            f"refusing to resume {where}: the config differs from the checkpoint's "
            f"(checkpoint -> now):\n  " + "\n  ".join(diffs)
            + "\nresume with the same config (and overrides), or start a new --run-dir" + hint)
    return grown if extend else []


def _grows(saved, cfg, key: str) -> bool:
    section, name = key.split(".")
    try:
        return int(cfg[section][name]) > int(saved[section][name])
    except (KeyError, TypeError, ValueError):
        return False

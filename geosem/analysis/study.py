"""Run a study: train, evaluate and diagnose every variant x seed, resumably; then report.

Layout under the study folder::

    runs/<variant>/seed<s>/            the training run (checkpoints/, tb/, config.yaml, ...)
        study_run.json                 definition hash + finished stages (train, eval_<ckpt>, diagnose_<ckpt>)
        eval/<ckpt>_<split>/           geosem eval output (last and best; split as evaluated: test_same)
        diagnose/<ckpt>_<split>/       geosem diagnose output (docs/training.md, "Output names")
    study.json, study.md, fig_*.png    the report (geosem.analysis.study_report)

A finished stage is reused; an unfinished one is (re)done: training continues from its latest
checkpoint (``--resume auto``), evaluation and diagnosis are rerun. A run whose definition (its
resolved training config, the study's eval / diagnose settings) changed is refused with the
differences listed, never silently reused.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

from geosem.analysis.study_config import (
    RANSAC_MODES,
    Run,
    StudyConfig,
    diagnose_dir,
    eval_dir,
    run_overrides,
    variant_config_path,
)
from geosem.config import ConfigError


class StudyError(RuntimeError):
    """A study that cannot continue (changed definition, failed training)."""


def study_dir(study: StudyConfig, out: str | Path | None) -> Path:
    return Path(out) if out else Path(study.out_dir or f"runs/study_{study.name}")


def plan_runs(study: StudyConfig, out: Path) -> list[Run]:
    """Every (variant, seed) with its resolved config (a bad override fails here, before training).

    Seed-major order (every variant's first seed, then every variant's second, ...), so a study
    stopped part-way has comparable runs of every variant rather than all seeds of a few."""
    from geosem.config import load_config

    runs = []
    for seed in study.seeds:
        for v in study.variants:
            try:
                cfg = load_config(variant_config_path(study, v), run_overrides(study, v, seed))
            except ConfigError as e:
                raise ConfigError(f"{study.source}: variant {v.name!r}: {e}") from e
            runs.append(Run(v, seed, out / "runs" / v.name / f"seed{seed}", cfg))
    return runs


def relevant(defn: dict) -> dict:
    """``defn`` without the model sections of back ends the run does not use
    (``geosem.models.config.BACKEND_SECTIONS``)."""
    from geosem.models.config import foreign_backend_key

    tc = defn.get("train_config", {})
    model = tc.get("model", {})
    if not isinstance(model, dict):
        return defn
    backend = str(model.get("backend", "fg2"))
    keep = {k: v for k, v in model.items() if not foreign_backend_key(f"model.{k}", backend)}
    return {**defn, "train_config": {**tc, "model": keep}}


def definition(study: StudyConfig, run: Run) -> dict:
    """What a run's results depend on (the code revision aside; settings of other back ends aside)."""
    from omegaconf import OmegaConf

    return relevant({
        "train_config": OmegaConf.to_container(run.cfg, resolve=True),
        "eval": asdict(study.eval),
        "diagnose": asdict(study.diagnose),
    })


def definition_sha(defn: dict) -> str:
    return hashlib.sha256(json.dumps(defn, sort_keys=True).encode()).hexdigest()[:16]


def _flat(d, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _changes(old: dict, new: dict) -> list[str]:
    a, b = _flat(old), _flat(new)
    return [
        f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k, "(absent)") != b.get(k, "(absent)")
    ]


class RunState:
    """``study_run.json`` of one run: its definition and the stages it finished."""

    def __init__(self, run: Run, defn: dict):
        self.path, self.defn = run.dir / "study_run.json", defn
        self.data = {"definition_sha": definition_sha(defn), "definition": defn, "stages": {}}
        if self.path.is_file():
            old = json.loads(self.path.read_text())
            if old.get("definition_sha") != self.data["definition_sha"]:
                diff = _changes(relevant(old.get("definition", {})), defn)
                if not diff:  # only another back end's settings differed (or none: the old hash)
                    self.data["stages"] = old.get("stages", {})
                    for k in ("keys_added_since_run",):
                        if k in old:
                            self.data[k] = old[k]
                    self.save()
                    return
                if diff and all(": '(absent)' -> " in d for d in diff):
                    self._accept_new_keys(run, old, diff)
                    return
                raise StudyError(
                    f"run {run.key} in {run.dir} was made with another definition; changed: "
                    f"{'; '.join(diff[:8]) or '(unknown)'}{' ...' if len(diff) > 8 else ''}. Give the "
                    f"variant a new name, or delete {run.dir} to rerun it"
                )
            self.data["stages"] = old.get("stages", {})

    def _accept_new_keys(self, run: Run, old: dict, added: list[str]) -> None:
        """Keys the code added since the run (its old definition lacks them) do not invalidate it;
        they are recorded and reported. Any changed or removed value does."""
        self.data["stages"] = old.get("stages", {})
        self.data["keys_added_since_run"] = sorted(set(old.get("keys_added_since_run", [])) | set(added))
        print(f"geosem study: {run.key}: reusing the finished stages; keys added to the configs since "
              f"it ran: {'; '.join(added[:6])}{' ...' if len(added) > 6 else ''}", file=sys.stderr)
        self.save()

    def done(self, stage: str) -> bool:
        return bool(self.data["stages"].get(stage, {}).get("done"))

    def mark(self, stage: str, seconds: float, **extra) -> None:
        self.data["stages"][stage] = {"done": True, "seconds": round(seconds, 1), **extra}
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(f".tmp-{os.getpid()}")  # two study processes never share one
        tmp.write_text(json.dumps(self.data, indent=1))
        tmp.replace(self.path)


def checkpoint_of(run: Run, kind: str) -> tuple[Path, int]:
    """``(folder, step)`` of the run's ``last`` or ``best`` checkpoint (``best`` falls back to
    ``last`` when the run never validated)."""
    from geosem.train.checkpoint import CheckpointError, best_for_reading, latest_checkpoint

    last = latest_checkpoint(run.dir)
    if last is None:
        raise StudyError(f"run {run.key}: no checkpoint under {run.dir / 'checkpoints'}")
    path = last
    if kind == "best":  # best/ verified against trainer.json (re-copied after a kill), never silently last
        try:
            path = best_for_reading(run.dir, logging.getLogger("geosem.train")) or last
        except CheckpointError as e:
            raise StudyError(f"run {run.key}: {e}") from None
    return path, int(json.loads((path / "trainer.json").read_text())["global_step"])


def _train(run: Run, state: RunState) -> None:
    from geosem.train.cli_train import train_main

    t0 = time.perf_counter()
    code = train_main(run.cfg, run.dir, "auto")
    if code != 0:
        raise StudyError(
            f"run {run.key}: training stopped with exit status {code}; rerun the study to continue"
        )
    state.mark("train", time.perf_counter() - t0 + state.data["stages"].get("train", {}).get("seconds", 0.0))


def _evaluate(study: StudyConfig, run: Run, state: RunState, kind: str) -> None:
    from geosem.train.cli_eval import evaluate_checkpoint

    stage = f"eval_{kind}"
    if state.done(stage):
        return
    ckpt, step = checkpoint_of(run, kind)
    out = eval_dir(study, run, kind)
    t0 = time.perf_counter()
    twin = next(
        (
            k
            for k in study.eval.checkpoints
            if k != kind and state.done(f"eval_{k}") and state.data["stages"][f"eval_{k}"].get("step") == step
        ),
        None,
    )
    if twin is not None:  # the same checkpoint was evaluated already: reuse its files
        from geosem.train.serialize import atomic_dir

        with atomic_dir(out) as tmp:
            shutil.copytree(eval_dir(study, run, twin), tmp, dirs_exist_ok=True)
    else:
        evaluate_checkpoint(
            ckpt, study.eval.split, RANSAC_MODES[study.eval.ransac], out, list(study.eval.overrides)
        )
    state.mark(stage, time.perf_counter() - t0, step=step, checkpoint=str(ckpt), reused=twin)


def _diagnose(study: StudyConfig, run: Run, state: RunState, kind: str) -> None:
    from geosem.analysis.cli_diagnose import diagnose_checkpoint

    stage = f"diagnose_{kind}"
    if state.done(stage):
        return
    ckpt, step = checkpoint_of(run, kind)
    t0 = time.perf_counter()
    d = study.diagnose
    diagnose_checkpoint(ckpt, d.split, d.max_samples, diagnose_dir(study, run, kind), d.viz)
    state.mark(stage, time.perf_counter() - t0, step=step, checkpoint=str(ckpt))


def stages(study: StudyConfig) -> list[str]:
    out = ["train"] + [f"eval_{k}" for k in study.eval.checkpoints]
    return out + ([f"diagnose_{k}" for k in study.diagnose.checkpoints] if study.diagnose.enabled else [])


def execute(study: StudyConfig, run: Run) -> RunState:
    """Train, evaluate and diagnose one run; finished stages are skipped."""
    from geosem.train.runlock import RunLock

    state = RunState(run, definition(study, run))
    state.save()
    if not state.done("train"):
        _train(run, state)
    # evaluation and diagnosis hold the run-dir lock as training does: a second study process on
    # the same --out skips the run (RunDirLocked names the holder and what it is doing)
    with RunLock(run.dir, doing="evaluating / diagnosing (geosem study)"):
        state = RunState(run, definition(study, run))  # stages another process finished meanwhile
        for kind in study.eval.checkpoints:
            _evaluate(study, run, state, kind)
        if study.diagnose.enabled:
            for kind in study.diagnose.checkpoints:
                _diagnose(study, run, state, kind)
    return state


def _finished(study: StudyConfig, run: Run) -> bool:
    state = RunState(run, definition(study, run))  # raises on a changed definition
    return all(state.done(s) for s in stages(study))


def select_variants(study: StudyConfig, only: list[str] | None) -> set[str]:
    """The variant names ``--only`` asks to run (every variant when None); unknown names refused."""
    names = [v.name for v in study.variants]
    if not only:
        return set(names)
    unknown = [n for n in only if n not in names]
    if unknown:
        raise StudyError(f"--only: no variant {', '.join(map(repr, unknown))} in {study.source}; "
                         f"its variants: {', '.join(names)}")
    return set(only)


def finished_runs(study: StudyConfig, runs: list[Run]) -> list[Run]:
    """The runs whose every stage is done (the report is written from these)."""
    return [r for r in runs if _finished(study, r)]


def run_study(
    study: StudyConfig, out: Path, progress: bool = True, command: str = "", only: list[str] | None = None
) -> dict:
    """Every run (reusing finished ones) of the selected variants (``only``; default all), then the
    report over every finished run of the study; returns ``study.json``'s content.

    Two processes may run disjoint ``only`` selections into one study folder at once (each run
    folder is locked by its training); the last one to finish writes the report of both."""
    from tqdm.auto import tqdm

    from geosem.analysis.study_report import write_report
    from geosem.train.runlock import RunDirLocked

    out.mkdir(parents=True, exist_ok=True)
    selected = select_variants(study, only)
    all_runs = plan_runs(study, out)
    runs = [r for r in all_runs if r.variant.name in selected]
    finished = [_finished(study, r) for r in all_runs]  # checks every definition before any work
    finished = [f for r, f in zip(all_runs, finished) if r.variant.name in selected]
    bar = tqdm(
        total=len(runs),
        initial=sum(finished),
        unit="run",
        desc=f"study {study.name}",
        disable=None if progress else True,  # None: off when stderr is not a terminal
        dynamic_ncols=True,
        file=sys.stderr,
    )
    try:
        for run, done in zip(runs, finished):
            if done:
                continue
            bar.set_postfix_str(run.key)
            try:
                execute(study, run)
            except RunDirLocked as e:  # another process (a disjoint --only, or a stray) trains it
                print(f"geosem study: skipping {run.key}: {e}", file=sys.stderr)
                continue
            bar.update(1)
    finally:
        bar.close()
    return write_report(study, finished_runs(study, all_runs), out, command, planned=all_runs)

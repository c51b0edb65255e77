"""``geosem replay RUN [--steps N] [--from STEP] [key=value ...]``: is this run reproducible here?

Re-runs the first ``N`` optimizer steps of a finished or running run (or, with ``--from STEP``,
from its recorded checkpoint at ``STEP`` on) with the run's recorded ``config.yaml`` (and so its
data order: the epoch permutation, the per-sample augmentation and loss draws are all keyed by the
config's seeds), in a scratch folder, as a separate ``geosem train`` process (``torchrun`` for
``replay.processes=K``). The replay stops at the recorded checkpoint ``N`` (default: the first
recorded checkpoint after the start) and is compared with it:

- **weights**: every tensor of ``model.safetensors``, bit for bit, else its largest absolute
  difference; the tensors beyond ``--tol`` are named;
- **loss curve**: every ``train/loss/*`` scalar both logged to TensorBoard (the recorded
  ``train.log_every``: each point averages the steps since the previous one), the first logged
  step where one differs;
- **RNG state**: the python / numpy / torch / device generators of process 0 after step ``N``;
- the data position (epoch, step within the epoch) and the machine fingerprints (``env.json`` of
  the run against this machine's).

Verdict: ``identical`` (weights, losses and RNG state bit for bit), ``within tolerance`` (weights
within ``--tol`` and losses within ``--tol`` relative) or ``different``. ``key=value`` overrides
replay it under another setting and the report names them: a precision (``train.mixed_precision=
no``), a thread count (``run.threads=1``), a process count (``replay.processes=2``, a key of this
command only), a seed. Exit status 0 identical, 1 within tolerance, 3 different, 2 on an error.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

HELP = "re-run a run's first steps from its recorded config and data order and compare with its checkpoint"
EXIT = {"identical": 0, "within tolerance": 1, "different": 3}


def add_arguments(p) -> None:
    p.add_argument("run", help="run directory (config.yaml, checkpoints/, tb/) of a finished or running run")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="replay up to this recorded checkpoint step (default: the first one after the start)",
    )
    p.add_argument(
        "--from",
        dest="start",
        type=int,
        default=None,
        metavar="STEP",
        help="start from the recorded checkpoint at STEP instead of step 0",
    )
    p.add_argument(
        "--tol",
        type=float,
        default=1e-5,
        help="tolerance: largest absolute weight difference and relative loss difference (1e-5)",
    )
    p.add_argument("--out", default=None, help="scratch folder, kept (default: a temporary folder, removed)")
    p.add_argument("--json", default=None, help="also write the report as JSON here")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="replay under other settings: config keys, and replay.processes=K",
    )


class ReplayError(ValueError):
    """The run cannot be replayed (message: what is missing)."""


# ---- planning ---------------------------------------------------------------------------------
def recorded_steps(run: Path) -> list[int]:
    from geosem.train.checkpoint import STEP_RE, list_checkpoints

    return [
        int(STEP_RE.match(p.name).group(1))
        for p in list_checkpoints(run / "checkpoints")
        if (p / "model.safetensors").is_file()
    ]


def plan(run: Path, steps: int | None, start: int | None) -> tuple[int, int]:
    """``(start, end)`` recorded checkpoint steps (start 0: from scratch)."""
    if not (run / "config.yaml").is_file():
        raise ReplayError(f"{run}: no config.yaml; pass a run directory written by geosem train")
    have = recorded_steps(run)
    if not have:
        raise ReplayError(f"{run}: no recorded checkpoint (checkpoints/step_<N>) to compare with")
    start = start or 0
    if start and start not in have:
        raise ReplayError(f"--from {start}: {run} has no checkpoint at step {start}; recorded: {have}")
    after = [s for s in have if s > start]
    end = steps if steps is not None else (after[0] if after else None)
    if end is None or end not in have or end <= start:
        raise ReplayError(
            f"--steps {steps}: {run} has no recorded checkpoint after step {start} at that step; "
            f"recorded: {have}"
        )
    return start, end


def split_overrides(overrides: list[str]) -> tuple[list[str], int]:
    """Config overrides and ``replay.processes``."""
    cfg, processes = [], 1
    for o in overrides:
        key, eq, value = o.partition("=")
        if not eq:
            raise ReplayError(f"override {o!r}: expected key=value")
        if key == "replay.processes":
            try:
                processes = int(value)
            except ValueError:
                raise ReplayError(f"replay.processes={value!r}: expected a process count") from None
            if processes < 1:
                raise ReplayError(f"replay.processes={processes}: expected >= 1")
        else:
            cfg.append(o)
    return cfg, processes


def changed_keys(run: Path, overrides: list[str]) -> list[str]:
    """``key: recorded -> replayed`` for every override that changes the recorded config."""
    from omegaconf import OmegaConf

    from geosem.config import load_config

    rec = OmegaConf.to_container(load_config(run / "config.yaml", []))
    new = OmegaConf.to_container(load_config(run / "config.yaml", overrides))
    out = []
    for o in overrides:
        key = o.partition("=")[0]
        a, b = rec, new
        for part in key.split("."):
            a, b = a.get(part) if isinstance(a, dict) else None, b.get(part) if isinstance(b, dict) else None
        if a != b:
            out.append(f"{key}: {a} -> {b}")
    return out


# ---- running ----------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_replay_config(run: Path, scratch: Path, overrides: list[str]) -> Path:
    from geosem.config import load_config
    from geosem.train.state import config_yaml

    cfg = load_config(run / "config.yaml", overrides)
    path = scratch / "replay_config.yaml"
    path.write_text(config_yaml(cfg))
    return path


def seed_checkpoint(run: Path, scratch: Path, start: int, config_text: str) -> Path:
    """The recorded checkpoint ``start`` copied into the scratch run, with the replay's config
    (so that a replay under other settings may resume it)."""
    from geosem.train.checkpoint import step_dir

    src = step_dir(run / "checkpoints", start)
    dst = step_dir(scratch / "run" / "checkpoints", start)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, dst)
    (dst / "config.yaml").write_text(config_text)
    return dst


def replay_command(config: Path, run_dir: Path, end: int, processes: int, resume: Path | None) -> list[str]:
    train = [
        "-m",
        "geosem",
        "train",
        "--config",
        str(config),
        "--run-dir",
        str(run_dir),
        "--stop-at-step",
        str(end),
    ]
    if resume is not None:
        train += ["--resume", str(resume)]
    if processes == 1:
        return [sys.executable, *train]
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        str(processes),
        "--master_addr",
        "127.0.0.1",
        "--master_port",
        str(_free_port()),
        *train,
    ]


def run_replay(cmd: list[str], device: str, log_path: Path) -> None:
    env = dict(os.environ)
    if device == "cpu" or device.startswith("cpu"):
        env["ACCELERATE_USE_CPU"] = "1"
    with open(log_path, "w") as log:
        res = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    if res.returncode != 0:
        tail = log_path.read_text(errors="replace").splitlines()[-15:]
        raise ReplayError(f"the replay run failed (exit {res.returncode}; {log_path}):\n" + "\n".join(tail))


# ---- comparing --------------------------------------------------------------------------------
def weight_report(a: dict, b: dict, tol: float) -> dict:
    """Recorded ``a`` vs replayed ``b``: ``identical`` / ``max_abs`` / ``worst`` / ``beyond`` (sorted)."""
    diffs = {}
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b or a[k].shape != b[k].shape:
            diffs[k] = float("inf")
            continue
        diffs[k] = 0.0 if a[k].equal(b[k]) else float((a[k].double() - b[k].double()).abs().max())
    worst = max(diffs, key=diffs.get) if diffs else ""
    beyond = sorted((k for k, d in diffs.items() if d > tol), key=lambda k: -diffs[k])
    return {
        "tensors": len(diffs),
        "identical": all(d == 0 for d in diffs.values()),
        "n_differ": sum(d > 0 for d in diffs.values()),
        "max_abs": diffs.get(worst, 0.0),
        "worst": worst,
        "beyond": [{"tensor": k, "max_abs": diffs[k]} for k in beyond],
    }


def loss_report(rec: dict, rep: dict, start: int, end: int, tol: float) -> dict:
    """First logged step in ``(start, end]`` where a ``train/loss/*`` curve differs (bitwise / beyond tol)."""
    first = first_tol = None
    worst = 0.0
    steps = 0
    for tag in sorted(set(rec) & set(rep)):
        common = sorted(s for s in set(rec[tag]) & set(rep[tag]) if start < s <= end)
        steps = max(steps, len(common))
        for s in common:
            a, b = rec[tag][s], rep[tag][s]
            rel = abs(a - b) / max(abs(a), 1e-12)
            worst = max(worst, rel)
            if a != b and (first is None or s < first["step"]):
                first = {"step": s, "tag": tag, "recorded": a, "replayed": b, "rel": rel}
            if rel > tol and (first_tol is None or s < first_tol["step"]):
                first_tol = {"step": s, "tag": tag, "recorded": a, "replayed": b, "rel": rel}
    return {
        "steps": steps,
        "identical": first is None,
        "first_difference": first,
        "first_beyond_tol": first_tol,
        "max_rel": worst,
    }


def rng_report(rec: dict | None, rep: dict | None) -> dict:
    import torch

    if rec is None or rep is None:
        return {"compared": False, "identical": False, "differ": []}
    differ = []
    for k in sorted(set(rec) | set(rep)):
        a, b = rec.get(k), rep.get(k)
        same = (torch.is_tensor(a) and torch.is_tensor(b) and a.shape == b.shape and a.equal(b)) or (
            not torch.is_tensor(a) and a == b
        )
        if not same:
            differ.append(k.split(".")[0])
    differ = sorted(set(differ))
    return {"compared": True, "identical": not differ, "differ": differ}


def _recorded_fingerprint(run_dir: Path) -> dict | None:
    try:
        return json.loads((run_dir / "env.json").read_text()).get("fingerprint")
    except (OSError, ValueError):
        return None


def fingerprint_report(run: Path, replayed: Path) -> dict:
    """The recorded run's machine fingerprint (its ``env.json``) against the replay's (the scratch
    run's ``env.json``, written by the replay process with its threads and deterministic flags)."""
    from devices.fingerprint import fingerprint_differences

    rec, here = _recorded_fingerprint(run), _recorded_fingerprint(replayed)
    if rec is None or here is None:
        return {
            "recorded": None if rec is None else rec.get("digest"),
            "here": None if here is None else here.get("digest"),
            "equal": None,
            "differences": [],
        }
    diff = fingerprint_differences(rec, here)
    return {"recorded": rec.get("digest"), "here": here.get("digest"), "equal": not diff, "differences": diff}


def verdict(w: dict, loss: dict, rng: dict, tol: float) -> str:
    if w["identical"] and loss["identical"] and (rng["identical"] or not rng["compared"]):
        return "identical"
    if not w["beyond"] and loss["first_beyond_tol"] is None:
        return "within tolerance"
    return "different"


def replay(
    run: Path,
    steps: int | None = None,
    start: int | None = None,
    overrides: list[str] | None = None,
    tol: float = 1e-5,
    out: Path | None = None,
) -> dict:
    from geosem.config import load_config
    from geosem.train.checkpoint import _read_state, read_tensors, step_dir
    from geosem.train.compare_runs import loss_curves

    run = Path(run)
    start, end = plan(run, steps, start)
    cfg_over, processes = split_overrides(list(overrides or []))
    changed = changed_keys(run, cfg_over)
    cfg = load_config(run / "config.yaml", cfg_over)
    scratch = Path(out) if out else Path(tempfile.mkdtemp(prefix="geosem-replay-"))
    if out:
        shutil.rmtree(scratch / "run", ignore_errors=True)
    scratch.mkdir(parents=True, exist_ok=True)
    try:
        config = write_replay_config(run, scratch, cfg_over)
        resume = seed_checkpoint(run, scratch, start, config.read_text()) if start else None
        cmd = replay_command(config, scratch / "run", end, processes, resume)
        run_replay(cmd, str(cfg.run.device), scratch / "replay.log")
        rec_ck, rep_ck = step_dir(run / "checkpoints", end), step_dir(scratch / "run" / "checkpoints", end)
        if not (rep_ck / "model.safetensors").is_file():
            raise ReplayError(f"the replay wrote no checkpoint at step {end} ({scratch / 'replay.log'})")
        w = weight_report(
            read_tensors(rec_ck / "model.safetensors"), read_tensors(rep_ck / "model.safetensors"), tol
        )
        loss = loss_report(loss_curves(run), loss_curves(scratch / "run"), start, end, tol)

        def rng(folder):
            has = (folder / "rng_rank0.json").is_file() and (folder / "rng_rank0.safetensors").is_file()
            return _read_state(folder, "rng_rank0") if has else None

        r = rng_report(rng(rec_ck), rng(rep_ck))
        pos = [json.loads((c / "trainer.json").read_text()) for c in (rec_ck, rep_ck)]
        position = {k: [p.get(k) for p in pos] for k in ("global_step", "epoch", "step_in_epoch")}
        rep = {
            "run": str(run),
            "start": start,
            "end": end,
            "overrides": list(overrides or []),
            "changed": changed,
            "processes": processes,
            "tol": tol,
            "scratch": str(scratch) if out else None,
            "weights": w,
            "loss": loss,
            "rng": r,
            "position": position,
            "fingerprint": fingerprint_report(run, scratch / "run"),
        }
        rep["verdict"] = verdict(w, loss, r, tol)
        return rep
    finally:
        if not out:
            shutil.rmtree(scratch, ignore_errors=True)


def format_report(rep: dict) -> str:
    w, loss, r, fp = rep["weights"], rep["loss"], rep["rng"], rep["fingerprint"]
    origin = "from scratch" if not rep["start"] else f"from its checkpoint at step {rep['start']}"
    lines = [
        f"replay of {rep['run']}: steps {rep['start']} -> {rep['end']} ({origin}), "
        f"{rep['processes']} process(es)"
    ]
    lines.append(
        "replayed under: "
        + ("; ".join(rep["changed"]) if rep["changed"] else "the recorded config")
        + ("" if rep["processes"] == 1 else f"; replay.processes={rep['processes']}")
    )
    if fp["equal"] is None:
        lines.append(
            f"machine fingerprint: recorded {fp['recorded'] or 'not recorded (env.json)'}, here {fp['here']}"
        )
    elif fp["equal"]:
        lines.append(f"machine fingerprint: equal ({fp['here']})")
    else:
        lines.append(
            f"machine fingerprint: recorded {fp['recorded']}, here {fp['here']}; differs in "
            + "; ".join(fp["differences"][:6])
        )
    if w["identical"]:
        lines.append(f"weights: identical ({w['tensors']} tensors bit for bit)")
    else:
        lines.append(
            f"weights: {w['n_differ']} of {w['tensors']} tensors differ; largest |recorded - replayed| "
            f"{w['max_abs']:.3e} at {w['worst']}"
        )
        if w["beyond"]:
            lines.append(
                f"  beyond the tolerance {rep['tol']:g}: "
                + ", ".join(f"{b['tensor']} ({b['max_abs']:.3e})" for b in w["beyond"][:10])
                + (f", ... ({len(w['beyond'])} in all)" if len(w["beyond"]) > 10 else "")
            )
    if not loss["steps"]:
        lines.append("loss curve: no logged step in common (TensorBoard train/loss/*)")
    elif loss["identical"]:
        lines.append(f"loss curve: identical at {loss['steps']} logged step(s)")
    else:
        f = loss["first_difference"]
        lines.append(
            f"loss curve: first differs at step {f['step']} ({f['tag']}: recorded {f['recorded']:.7g}, "
            f"replayed {f['replayed']:.7g}, relative {f['rel']:.2e}); largest relative difference "
            f"{loss['max_rel']:.2e}"
        )
        if loss["first_beyond_tol"] is not None:
            g = loss["first_beyond_tol"]
            lines.append(
                f"  first beyond the tolerance at step {g['step']} ({g['tag']}, relative {g['rel']:.2e})"
            )
    if not r["compared"]:
        lines.append("RNG state: not compared (a checkpoint without rng_rank0.*)")
    else:
        lines.append(
            "RNG state: identical" if r["identical"] else f"RNG state: differs ({', '.join(r['differ'])})"
        )
    p = rep["position"]
    if p["epoch"][0] != p["epoch"][1] or p["step_in_epoch"][0] != p["step_in_epoch"][1]:
        lines.append(
            f"data position differs: recorded epoch {p['epoch'][0]} step {p['step_in_epoch'][0]}, "
            f"replayed epoch {p['epoch'][1]} step {p['step_in_epoch'][1]}"
        )
    lines.append(f"verdict: {rep['verdict'].upper()}")
    if rep["scratch"]:
        lines.append(f"scratch run: {rep['scratch']}/run (log: {rep['scratch']}/replay.log)")
    return "\n".join(lines)


def run(args) -> int:
    try:
        rep = replay(
            Path(args.run),
            args.steps,
            args.start,
            args.overrides,
            args.tol,
            Path(args.out) if args.out else None,
        )
    except (ReplayError, FileNotFoundError) as e:
        print(f"geosem replay: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # a config error in an override
        print(f"geosem replay: error: {e}", file=sys.stderr)
        return 2
    print(format_report(rep))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1, default=str))
    return EXIT[rep["verdict"]]

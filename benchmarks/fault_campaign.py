"""Fault campaign on the real tiny GS-FG^2: kill, stop, damage, fill the disk of and double-start
a run, then check that ``--resume auto`` ends with the weights of an uninterrupted run, bit for
bit, and with ``best/`` a verified copy of the same best step; then the faults outside training.

    python benchmarks/fault_campaign.py [--kills 10] [--terms 4] [--damages 2] [--doubles 2]
                                        [--best-kills 1] [--disk-fulls 1] [--worker-errors 1]
                                        [--gen-kills 2] [--eval-kills 1]
                                        [--steps 12] [--seed 0] [--out DIR]

Injected into training attempts (the fault patched into the ``geosem train`` process): a SIGKILL
inside the copy of a new best checkpoint into ``best/`` (the first attempt: its first validation
finds a best), and a full disk (``ENOSPC``) at a checkpoint write, which must end the attempt
with exit 2 within 30 s of the error although a loader worker is alive. Outside training: an
exception in a DataLoader worker (2 workers; non-zero exit within 30 s of the error), SIGKILLs
of ``geosem synth --preset tiny`` at random moments of its writing (every folder under its final
name complete or absent; the rerun gives the reference generation exactly), and a SIGKILL inside
the writes of ``geosem eval`` (the previous folder stays whole; a rerun replaces it and removes
the killed writer's temporary folder).

Every training is a ``geosem train --resume auto`` subprocess (CPU, ``run.deterministic=true``,
one thread, one loader worker, 5 steps per epoch, a checkpoint every 2 steps, validation every 4,
images every 3). Faults, in a seeded random order, each at a random moment after the training
loop started: SIGKILL, SIGTERM, a truncated ``model.safetensors`` in the newest checkpoint before
a restart, a second ``geosem train`` into the same run dir while one runs. Prints one line per
fault and a table: faults tried, survived (the run went on and ended bit-identical), and the work
lost (optimizer steps computed twice because of the fault).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OVERRIDES = ["run.deterministic=true", "train.global_batch=2", "data.num_workers=1", "train.val_every=4",
             "train.image_every=3", "train.ckpt_every=2", "train.keep_last=2", "train.log_every=1"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def command(run_dir: Path, steps: int, patch: str = "", extra: tuple[str, ...] = ()) -> list[str]:
    """``geosem train --resume auto`` of the campaign; ``patch``: Python source run first (a fault
    injected into this process), then the same command as the process's own (exit watchdog on)."""
    argv = ["train", "--config", str(ROOT / "configs" / "tiny.yaml"), "--run-dir", str(run_dir), "--resume",
            "auto", *OVERRIDES, f"train.max_steps={steps}", *extra]
    if not patch:
        return [sys.executable, "-m", "geosem", *argv]
    return python_c(patch, argv)


def python_c(patch: str, argv: list[str]) -> list[str]:
    """``python -c``: ``patch``, then ``geosem <argv>`` as the process's own command."""
    code = f"import sys\n{patch}\nfrom geosem.cli import main\nsys.argv = ['geosem'] + {argv!r}\n"
    return [sys.executable, "-c", code + "sys.exit(main())\n"]


# faults injected into a training attempt (Python source run before `geosem train`)
PATCHES = {
    # SIGKILL inside the copy of a new best checkpoint into best/ (after step_<N> was saved)
    "kill in best/ copy": """
import os, signal
import geosem.train.checkpoint as ck
_copy, _n = ck._copy_synced, [0]
def _copy_then_die(src, dst):
    _n[0] += 1
    if _n[0] == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    _copy(src, dst)
ck._copy_synced = _copy_then_die
""",
    # the disk fills up at the first checkpoint of the attempt (a loader worker is alive)
    "disk full": """
import errno
import geosem.train.checkpoint as ck
def _full(*a, **k):
    raise OSError(errno.ENOSPC, "No space left on device")
ck.write_tensors = _full
""",
    # an exception in the dataset, raised in a DataLoader worker
    "error with workers": """
import geosem.data.sample as sample
def _fault(self, i):
    raise RuntimeError("injected fault in sample %d" % i)
sample.CrossViewDataset.load = _fault
""",
    # SIGKILL after the first mode's predictions of an evaluation were written
    "kill in eval writes": """
import os, signal
import geosem.train.evaluate as ev
_write = ev.write_predictions
def _write_then_die(path, rows):
    _write(path, rows)
    os.kill(os.getpid(), signal.SIGKILL)
ev.write_predictions = _write_then_die
""",
}
EXIT_AFTER_ERROR_S = 30.0


def timed_run(cmd: list[str], log: Path, marker: str, timeout: float = 600.0
              ) -> tuple[int | None, float, str]:
    """Run ``cmd``; ``(exit status or None when it hung past timeout, seconds from the first line
    containing marker to the exit, output)``."""
    import threading

    seen: list[float] = []
    lines: list[str] = []
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, errors="replace")

    def read():
        for line in proc.stdout:
            lines.append(line)
            if marker in line and not seen:
                seen.append(time.monotonic())

    t = threading.Thread(target=read, daemon=True)
    t.start()
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        code = None
    t.join(5)
    text = "".join(lines)
    log.write_text(text)
    return code, (time.monotonic() - seen[0]) if seen else float("inf"), text


def log_text(run_dir: Path) -> str:
    p = run_dir / "train.log"
    return p.read_text(errors="replace") if p.is_file() else ""


def starts(run_dir: Path) -> int:
    return log_text(run_dir).count("INFO run directory")


def wait_started(run_dir: Path, before: int, proc, timeout: float = 300.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and proc.poll() is None:
        if starts(run_dir) > before:
            return True
        time.sleep(0.02)
    return False


def loop_seconds(run_dir: Path) -> float:
    """Seconds from the start of the training loop to the end of the run (train.log stamps)."""
    text = log_text(run_dir)

    def stamp(marker: str) -> float:
        from datetime import datetime

        line = next(ln for ln in text.splitlines() if marker in ln)  # "2026-01-02 03:04:05 [0/host] ..."
        return datetime.strptime(" ".join(line.split()[:2]), "%Y-%m-%d %H:%M:%S").timestamp()

    return max(1.0, (stamp("INFO run directory") - stamp("INFO finished at step")) * -1.0)


def last_step(text: str) -> int:
    steps = [int(m) for m in re.findall(r"INFO step (\d+)/", text)]
    return max(steps) if steps else 0


def resumed_from(text: str) -> int:
    found = re.findall(r"resumed \S+ at step (\d+)", text)
    return int(found[-1]) if found else 0


def final(run_dir: Path, steps: int):
    from safetensors.torch import load_file

    ck = run_dir / "checkpoints" / f"step_{steps:08d}"
    trainer = json.loads((ck / "trainer.json").read_text())
    return load_file(str(ck / "model.safetensors")), (trainer["best_val"], trainer["best_step"])


def truncate_newest(run_dir: Path) -> str:
    ckpts = sorted((run_dir / "checkpoints").glob("step_*"))
    if not ckpts:
        return "no checkpoint yet"
    f = ckpts[-1] / "model.safetensors"
    with open(f, "r+b") as fh:
        fh.truncate(os.path.getsize(f) // 3)
    return ckpts[-1].name


def second_writer(proc, run_dir: Path, steps: int, log: Path, tried, survived):
    """Start a twin of ``proc``; one of the two must exit 2 naming the other's pid. Returns the
    one that trains."""
    with open(log, "w") as f:
        twin = subprocess.Popen(command(run_dir, steps), cwd=ROOT, env=ENV, stdout=f,
                                stderr=subprocess.STDOUT)
        while proc.poll() is None and twin.poll() is None:
            time.sleep(0.02)
    loser, winner = (proc, twin) if proc.poll() is not None else (twin, proc)
    text = (log if loser is twin else Path(str(log).replace("b.log", ".log"))).read_text(errors="replace")
    refused = loser.wait() == 2 and f"is in use by pid {winner.pid}" in text
    tried["second writer"] += 1
    survived["second writer"] += int(refused and winner.poll() is None)
    print(f"second writer: pid {loser.pid} exit {loser.returncode}: "
          f"{'refused, naming the holder ' + str(winner.pid) if refused else text[-300:]}")
    return winner


def campaign(args) -> int:
    import torch

    out = Path(args.out or tempfile.mkdtemp(prefix="geosem_faults_"))
    ref_dir, run_dir = out / "reference", out / "faulted"
    t0 = time.monotonic()
    code = subprocess.run(command(ref_dir, args.steps), cwd=ROOT, env=ENV, capture_output=True).returncode
    if code != 0:
        print(f"reference run failed ({code})")
        return 1
    plan = ["SIGKILL"] * args.kills + ["SIGTERM"] * args.terms + ["damage"] * args.damages
    period = loop_seconds(ref_dir)
    print(f"reference: {time.monotonic() - t0:.0f} s in all, training loop {period:.1f} s")
    rng = random.Random(args.seed)
    tried, survived, lost = defaultdict(int), defaultdict(int), defaultdict(int)
    side_faults(args, out, ref_dir, rng, tried, survived)  # first: they need only the reference
    plan += ["disk full"] * args.disk_fulls
    rng.shuffle(plan)
    # first: the kill in the best/ copy needs the attempt's first validation to find a new best
    plan = ["kill in best/ copy"] * min(1, args.best_kills) + ["second writer"] * args.doubles + plan
    best_repaired = []
    attempt, owed = 0, []  # (fault, step reached / damaged checkpoint's step, ...) until the next resume
    while True:
        fault = plan.pop(0) if plan else None
        few = len(list((run_dir / "checkpoints").glob("step_*"))) < 2  # then a refusal is by design
        while fault == "damage" and few and any(f != "damage" for f in plan):
            plan.append(fault)  # damage later, once there is a checkpoint to fall back to
            fault = plan.pop(0)
        if fault == "damage" and few:
            print("damage not tried: fewer than 2 checkpoints")
            fault = plan.pop(0) if plan else None
        if fault == "damage":  # damage the newest checkpoint, then restart: --resume auto must fall back
            damaged = truncate_newest(run_dir)
            tried[fault] += 1
            print(f"damage: truncated model.safetensors of {damaged}")
            step = int(damaged.split("_")[-1]) if damaged.startswith("step_") else 0
            owed.append(("damage", step, damaged))
            fault = plan.pop(0) if plan else None
        before_text, before = log_text(run_dir), starts(run_dir)
        if fault in PATCHES:  # a fault injected into the attempt itself
            hit, code = patched_attempt(fault, run_dir, args.steps, out / f"attempt_{attempt}.log", tried,
                                        survived)
            attempt += 1
            text = log_text(run_dir)[len(before_text):]
            owed = settle(owed, text, code, lost, survived, best_repaired)
            if hit:
                owed.append((fault, last_step(text)))
                continue
            if code == 0:
                break
            return 1
        with open(out / f"attempt_{attempt}.log", "w") as f:
            proc = subprocess.Popen(command(run_dir, args.steps), cwd=ROOT, env=ENV, stdout=f,
                                    stderr=subprocess.STDOUT)
            if fault == "second writer":  # two identical trainings at once: exactly one is refused
                proc, fault = second_writer(proc, run_dir, args.steps, out / f"attempt_{attempt}b.log",
                                            tried, survived), "SIGKILL"
            hit = False
            if fault is not None and wait_started(run_dir, before, proc):
                # spread the remaining faults evenly over the remaining steps, on average
                left = (args.steps - last_step(log_text(run_dir))) / args.steps
                faults_left = sum(f != "damage" for f in plan) + 1
                time.sleep(rng.uniform(0.0, 2.0 * period * left / faults_left))
                if proc.poll() is None:
                    proc.send_signal(getattr(signal, fault))
                    hit = True
            code = proc.wait()
        attempt += 1
        text = log_text(run_dir)[len(before_text):]
        owed = settle(owed, text, code, lost, survived, best_repaired)
        if hit:
            tried[fault] += 1
            owed.append((fault, last_step(text)))
            print(f"{fault}: exit {code} after step {owed[-1][1]}")
            continue
        if code == 0:
            if plan or fault is not None:
                print("the run finished before every fault was tried; use a larger --steps")
            break
        if code != 143:
            print(f"attempt {attempt} failed with exit {code}; see {out}/attempt_{attempt - 1}.log")
            return 1
    weights, best = final(run_dir, args.steps)
    ref_w, ref_best = final(ref_dir, args.steps)
    from geosem.train.checkpoint import best_problem

    same = best == ref_best and all(torch.equal(ref_w[k], weights[k]) for k in ref_w)
    best_ok = best_problem(run_dir / "checkpoints", ref_best[1]) is None  # a verified copy of the best step
    n_tensors = sum(not torch.equal(ref_w[k], weights[k]) for k in ref_w)
    for f in ("SIGKILL", "SIGTERM", "disk full"):
        survived[f] = survived[f] if same else 0
    survived["SIGKILL"], survived["SIGTERM"] = (tried["SIGKILL"], tried["SIGTERM"]) if same else (0, 0)
    survived["kill in best/ copy"] = sum(best_repaired) if same and best_ok else 0
    if not same:
        survived["damage"] = 0
    verdict = "bit-identical" if same else f"{n_tensors} tensors differ"
    print(f"\nfinal weights vs the uninterrupted run: {verdict}; best (m, step) {best} vs {ref_best}; "
          f"best/ {'a verified copy of' if best_ok else 'NOT'} step {ref_best[1]}")
    print("\n| fault | tried | survived | optimizer steps recomputed |")
    print("| --- | ---: | ---: | ---: |")
    for f in ("SIGKILL", "SIGTERM", "damage", "second writer", *PATCHES, "kill in data generation"):
        if tried[f]:
            shown = lost[f] if f in lost or f in ("SIGKILL", "SIGTERM", "damage") else "-"
            print(f"| {f} | {tried[f]} | {survived[f]} | {shown} |")
    total, ok = sum(tried.values()), sum(survived.values())
    print(f"\n{total} faults, {ok} survived; {time.monotonic() - t0:.0f} s in all; run dirs under {out}")
    return 0 if same and best_ok and ok == total else 1


def settle(owed: list, text: str, code, lost, survived, best_repaired: list) -> list:
    """At the restart after faults: the work lost, the damage fallen back past, best/ repaired.
    Returns what is still owed (everything until an attempt resumed or started)."""
    if not owed or not (code == 0 or "resumed" in text or "starting from scratch" in text):
        return owed
    floor = resumed_from(text)  # work between a fault and the step the run resumed from
    for kind, reached, *damaged in reversed(owed):
        lost[kind] += max(0, reached - floor)
        if kind == "damage":
            fell_back = damaged[0] == "no checkpoint yet" or (
                "skipped a damaged checkpoint" in text and damaged[0] in text)
            survived[kind] += int(fell_back)
            note = f" past the damaged {damaged[0]}" if fell_back else ""
            print(f"  restart: resumed at step {floor}{note}")
        if kind == "kill in best/ copy":
            best_repaired.append("re-copied it from step_" in text)
            print(f"  restart: best/ {'re-copied' if best_repaired[-1] else 'NOT repaired'}")
        floor = max(floor, reached)
    return []


def patched_attempt(fault: str, run_dir: Path, steps: int, log: Path, tried, survived
                    ) -> tuple[bool, int | None]:
    """A training attempt with ``fault`` injected; ``(hit, exit status)``. A kill in the best/ copy
    must end the attempt by SIGKILL; a full disk must end it with exit 2 and the error printed,
    within 30 s of the error (a loader worker is alive)."""
    marker = "No space left on device" if fault == "disk full" else "\x00never"
    code, after, text = timed_run(command(run_dir, steps, PATCHES[fault]), log, marker)
    if fault == "kill in best/ copy":
        hit = code == -signal.SIGKILL
        tried[fault] += int(hit)  # survival is judged at the end: best/ re-copied, best identical
        print(f"{fault}: {'killed inside the copy' if hit else f'not hit (exit {code})'}")
        return hit, code
    hit = code is not None and code != 0
    tried[fault] += int(hit)
    ok = code == 2 and "geosem train: error: [Errno 28] No space left on device" in text and \
        after < EXIT_AFTER_ERROR_S
    survived[fault] += int(ok)  # and the final weights must be identical (checked at the end)
    print(f"{fault}: exit {code} {after:.1f} s after the error{'' if ok else ' (NOT a clean exit)'}")
    return hit, code


def side_faults(args, out: Path, ref_dir: Path, rng, tried, survived) -> None:
    """Faults outside the faulted training: an error in a loader worker, kills in the synthetic
    generation, a kill inside the writes of an evaluation."""
    for i in range(args.worker_errors):  # exits non-zero within 30 s of the error, the error printed
        fault = "error with workers"
        cmd = command(out / f"workers_{i}", 4, PATCHES[fault], ("data.num_workers=2",))
        code, after, text = timed_run(cmd, out / f"workers_{i}.log", "injected fault in sample")
        tried[fault] += 1
        ok = code not in (None, 0) and after < EXIT_AFTER_ERROR_S
        survived[fault] += int(ok)
        print(f"{fault}: exit {code} {after:.1f} s after the error")
    if args.gen_kills:
        generation_kills(args.gen_kills, out, rng, tried, survived)
    for i in range(args.eval_kills):
        eval_kill(out, ref_dir, i, tried, survived)


def tree(root: Path) -> dict[str, str]:
    """Content digest per file (safetensors: tensors and sorted metadata; their header order varies)."""
    import hashlib

    from safetensors import safe_open

    out = {}
    for p in sorted(root.rglob("*")):
        if not p.is_file() or p.name == ".geosem_synth":
            continue
        h = hashlib.sha256()
        if p.suffix == ".safetensors":
            with safe_open(str(p), framework="np") as f:
                h.update(repr(sorted((f.metadata() or {}).items())).encode())
                for k in sorted(f.keys()):  # noqa: SIM118
                    h.update(k.encode() + f.get_tensor(k).tobytes())
        else:
            h.update(p.read_bytes())
        out[p.relative_to(root).as_posix()] = h.hexdigest()
    return out


def generation_kills(n: int, out: Path, rng, tried, survived) -> None:
    """SIGKILL ``geosem synth --preset tiny`` at random moments; a folder under its final name must
    be complete (or absent), and the rerun must give the reference generation exactly."""
    synth = [sys.executable, "-m", "geosem", "synth", "--preset", "tiny", "--out"]
    subprocess.run(synth + [str(out / "gen_reference")], cwd=ROOT, env=ENV, capture_output=True, check=True)
    period = float(json.loads((out / "gen_reference" / "synth_info.json").read_text())["seconds"])
    ref = {name: tree(out / "gen_reference" / name) for name in ("VIGOR", "KITTI")}
    for i in range(n):
        gen = out / f"gen_{i}"
        proc = subprocess.Popen(synth + [str(gen)], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        while proc.poll() is None and not list(gen.glob(".synth.tmp-*")):  # the writing has begun
            time.sleep(0.02)
        delay = rng.uniform(0.0, 1.1) * period  # now and then after the end: the renames, the mark
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        partial = [name for name in ref if (gen / name).exists() and tree(gen / name) != ref[name]]
        subprocess.run(synth + [str(gen)], cwd=ROOT, env=ENV, capture_output=True, check=True)
        whole = all(tree(gen / name) == ref[name] for name in ref) and not list(gen.glob(".synth.tmp-*"))
        tried["kill in data generation"] += 1
        survived["kill in data generation"] += int(whole and not partial)
        print(f"kill in data generation: SIGKILL {delay:.1f} s into the writing (of {period:.0f} s); "
              f"partial folders under the final names: {partial or 'none'}; regenerated "
              f"{'whole' if whole else 'NOT whole'}")


def eval_kill(out: Path, ref_dir: Path, i: int, tried, survived) -> None:
    """A complete evaluation, then one SIGKILLed inside its writes: the folder must stay the
    complete old one (never a new mode folder beside old files), and a rerun completes it."""
    from geosem.analysis.compare import folder_metrics

    fault = "kill in eval writes"
    dest = out / f"eval_{i}"
    argv = ["eval", "--checkpoint", str(ref_dir), "--split", "val", "--ransac", "both", "--out", str(dest)]
    base = [sys.executable, "-m", "geosem", *argv]
    subprocess.run(base + ["eval.max_samples=8"], cwd=ROOT, env=ENV, capture_output=True, check=True)
    before = {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    code = subprocess.run(python_c(PATCHES[fault], argv + ["eval.max_samples=4"]), cwd=ROOT, env=ENV,
                          capture_output=True).returncode
    after = {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    subprocess.run(base + ["eval.max_samples=4"], cwd=ROOT, env=ENV, capture_output=True, check=True)
    n = len(folder_metrics(dest)["no_ransac/loc_m"].ids)  # min(4, the split's size)
    whole = n == json.loads((dest / "metrics.json").read_text())["no_ransac"]["n_samples"] > 0
    left = sorted(p.name for p in out.glob(f".{dest.name}.*"))  # the killed writer's files, removed
    ok = code == -signal.SIGKILL and after == before and whole and not left
    tried[fault] += 1
    survived[fault] += int(ok)
    print(f"{fault}: exit {code}; folder {'unchanged' if after == before else 'CHANGED'} after the kill; "
          f"the rerun wrote {n} samples; leftovers after the rerun: {left or 'none'}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=10)
    p.add_argument("--terms", type=int, default=4)
    p.add_argument("--damages", type=int, default=2)
    p.add_argument("--doubles", type=int, default=2)
    p.add_argument("--best-kills", type=int, default=1, help="SIGKILL inside the copy into best/ (0 or 1)")
    p.add_argument("--disk-fulls", type=int, default=1, help="ENOSPC at a checkpoint write of an attempt")
    p.add_argument("--worker-errors", type=int, default=1, help="an exception in a DataLoader worker")
    p.add_argument("--gen-kills", type=int, default=2, help="SIGKILLs of the synthetic generation")
    p.add_argument("--eval-kills", type=int, default=1, help="SIGKILLs inside the writes of geosem eval")
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    return campaign(p.parse_args())


if __name__ == "__main__":
    sys.exit(main())

"""Fault campaign on the real tiny GS-FG^2: kill, stop, damage and double-start a run, then check
that ``--resume auto`` ends with the weights of an uninterrupted run, bit for bit.

    python benchmarks/fault_campaign.py [--kills 10] [--terms 4] [--damages 2] [--doubles 2]
                                        [--steps 12] [--seed 0] [--out DIR]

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


def command(run_dir: Path, steps: int) -> list[str]:
    return [sys.executable, "-m", "geosem", "train", "--config", str(ROOT / "configs" / "tiny.yaml"),
            "--run-dir", str(run_dir), "--resume", "auto", *OVERRIDES, f"train.max_steps={steps}"]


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
    rng.shuffle(plan)
    plan = ["second writer"] * args.doubles + plan  # first, while the run has the most steps left
    tried, survived, lost = defaultdict(int), defaultdict(int), defaultdict(int)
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
        if owed and (code == 0 or "resumed" in text or "starting from scratch" in text):
            floor = resumed_from(text)  # work between a fault and the step the run resumed from
            for kind, reached, *damaged in reversed(owed):
                lost[kind] += max(0, reached - floor)
                if kind == "damage":
                    fell_back = damaged[0] == "no checkpoint yet" or (
                        "skipped a damaged checkpoint" in text and damaged[0] in text)
                    survived[kind] += int(fell_back)
                    note = f" past the damaged {damaged[0]}" if fell_back else ""
                    print(f"  restart: resumed at step {floor}{note}")
                floor = max(floor, reached)
            owed = []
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
    same = best == ref_best and all(torch.equal(ref_w[k], weights[k]) for k in ref_w)
    n_tensors = sum(not torch.equal(ref_w[k], weights[k]) for k in ref_w)
    for f in ("SIGKILL", "SIGTERM"):
        survived[f] = tried[f] if same else 0
    if not same:
        survived["damage"] = 0
    verdict = "bit-identical" if same else f"{n_tensors} tensors differ"
    print(f"\nfinal weights vs the uninterrupted run: {verdict}; best (m, step) {best} vs {ref_best}")
    print("\n| fault | tried | survived | optimizer steps recomputed |")
    print("| --- | ---: | ---: | ---: |")
    for f in ("SIGKILL", "SIGTERM", "damage", "second writer"):
        if tried[f]:
            print(f"| {f} | {tried[f]} | {survived[f]} | {lost[f] if f != 'second writer' else '-'} |")
    print(f"\n{sum(tried.values())} faults, {sum(survived.values())} survived; run dirs under {out}")
    return 0 if same else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=10)
    p.add_argument("--terms", type=int, default=4)
    p.add_argument("--damages", type=int, default=2)
    p.add_argument("--doubles", type=int, default=2)
    p.add_argument("--steps", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    return campaign(p.parse_args())


if __name__ == "__main__":
    sys.exit(main())

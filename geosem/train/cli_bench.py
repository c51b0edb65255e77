"""``geosem bench``: training throughput, step-time split and peak memory; 1-vs-2 process scaling.

Cases: ``demo`` (the shipped ``demo`` config), ``paper`` (the paper's GS-FG^2 sizes: 41x41x11 grid,
six 1024-wide planar blocks, FG^2's descriptor projection, 64 radial bins, 1024-channel
features) and ``paper_dagger`` (FG^2-dagger at paper size: FG^2's six cross-attention blocks
and descriptor projection) at a small batch. Without DINOv2 weights the paper cases feed random
1024-channel features (the ``pointwise`` encoder) on feature maps of DINOv2's token grid
(ground 51x102, satellite 45x45). The scaling figure runs
the demo case again under ``torchrun --nproc_per_node 2`` (gloo) at the same global batch.
``--device`` picks the device of the timed runs (default ``auto``; the scaling figure runs on CPUs
only). Writes ``bench.json``. A benchmark script, not a test: figures depend on the machine.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HELP = "benchmark training throughput (samples/s, data vs compute time, memory, CPU scaling)"
PAPER = ["model.encoder.name=pointwise", "model.encoder.channels=1024", "model.encoder.trainable=false",
         "data.grd_size=[102,204]", "data.sat_size=[90,90]", "train.global_batch=2"]
PAPER_MODEL = {  # the model settings of configs/vigor_cross_unknown_{gs_fg2,fg2_dagger}.yaml
    "paper": ["model.lifting=sample", "model.height_mode=radial", "model.planar_blocks=6",
              "model.planar_dim=1024", "model.planar_heads=8", "model.planar_ffn_ratio=1.0"],
    "paper_dagger": ["model.lifting=fg2_cross_attention", "model.height_mode=learned_softmax",
                     "model.fg2_blocks=6", "model.fg2_heads=8", "model.fg2_points=4",
                     "model.fg2_ffn_ratio=1.0",
                     "loss.geometry=false", "loss.semantic=false", "loss.hard_negative=false"],
}


# keys of a timing run: no validation, checkpoints or progress bar; data in the main process
TIMING = ["train.val_every=-1", "train.ckpt_every=0", "train.progress=false", "data.num_workers=0"]


def add_arguments(p) -> None:
    p.add_argument("--cases", default="demo,paper,paper_dagger",
                   help="comma-separated: demo, paper, paper_dagger")
    p.add_argument("--steps", type=int, default=6, help="timed steps per case (after 2 warm-up steps)")
    p.add_argument("--device", default="auto",
                   help="run.device of the timed runs: auto | npu | cuda | cpu, optionally :index (default "
                        "auto: the device this machine has; an unusable explicit device is an error)")
    p.add_argument("--no-scaling", action="store_true", help="skip the 2-process CPU run (CPU only)")
    p.add_argument("--out", default="runs/bench/bench.json")
    p.add_argument("--worker", default=None, help=argparse_hidden())


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


def case_overrides(case: str) -> tuple[str, list[str]]:
    if case == "demo":
        return "demo", []
    if case in PAPER_MODEL:
        return "demo", [
            "model.grid.n=41", "model.grid.n_z=11", "model.descriptor_dim=128", "model.radial_bins=64",
            "model.radial_hidden=128", "model.vertical_hidden=64", "model.sat_hidden=256",
            "model.semantic_hidden=64", "model.num_correspondences=1024", "model.projector=fg2",
            "model.proj_dims=[512,256,128]", "model.proj_attn_layers=3", "model.proj_attn_heads=8",
            *PAPER_MODEL[case], *PAPER]
    raise ValueError(f"unknown bench case {case!r}; known: demo, {', '.join(PAPER_MODEL)}")


def time_steps(cfg, steps: int, warmup: int = 2, quiet: bool = False) -> dict:
    """Time ``steps`` training steps of ``cfg`` after ``warmup`` ones, in a temporary run folder
    that is removed afterwards (also on an error). ``quiet``: only warnings reach the log."""
    from devices import memory_stats, reset_peak_memory
    from geosem.train.loop import Trainer
    from geosem.train.runlog import setup_text_log

    with tempfile.TemporaryDirectory(prefix="geosem-bench-") as tmp:
        setup_text_log(None, not quiet, to_file=False)
        tr = Trainer(cfg, Path(tmp) / "run")
        try:
            tr.train_set.set_epoch(0)
            tr.loader.sampler.set_epoch(0)
            it = iter(tr.loader)
            reset_peak_memory(tr.acc.device)
            data, compute = [], []
            for k in range(steps + warmup):
                _, _, _, d, c = tr._step(it)
                if k >= warmup:
                    data.append(d)
                    compute.append(c)
        finally:
            tr.tb.close()
        n = len(data)
        step = (sum(data) + sum(compute)) / n
        mem = memory_stats(tr.acc.device)
        return {"processes": tr.plan.processes, "plan": tr.plan.describe(), "steps": n,
                "samples_per_s": tr.plan.global_batch / step, "step_s": step, "data_s": sum(data) / n,
                "compute_s": sum(compute) / n, "peak_mem_mib": mem["peak_bytes"] / 2**20,
                "mem_source": mem["source"], "device": str(tr.acc.device), "threads": _threads(),
                "total_steps": tr.total_steps}


def time_case(case: str, steps: int, device: str = "cpu") -> dict:
    from geosem.config import load_config

    path, over = case_overrides(case)
    over = over + TIMING + [f"run.device={device}", f"train.max_steps={steps + 2}"]
    return {"case": case, **time_steps(load_config(path, over), steps)}


def _threads() -> int:
    import torch

    return torch.get_num_threads()


def two_process(case: str, steps: int) -> dict | None:
    with tempfile.TemporaryDirectory(prefix="geosem-bench-2p-") as tmp:  # removed afterwards
        out = Path(tmp) / "w.json"
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
               "29517", "-m", "geosem", "bench", "--worker", f"{case}:{steps}:{out}"]
        threads = str(max(1, (os.cpu_count() or 2) // 2))
        env = {**os.environ, "ACCELERATE_USE_CPU": "1", "OMP_NUM_THREADS": threads}
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if res.returncode != 0 or not out.is_file():
            print(res.stderr[-2000:], file=sys.stderr)
            return None
        return json.loads(out.read_text())


def run(args) -> int:
    from devices import DeviceUnavailable
    from geosem.config import ConfigError

    if args.worker:
        case, steps, out = args.worker.split(":", 2)
        result = time_case(case, int(steps))
        if int(os.environ.get("RANK", "0")) == 0:
            Path(out).write_text(json.dumps(result))
        return 0
    t0 = time.perf_counter()
    try:
        results = {"cases": [time_case(c, args.steps, args.device) for c in args.cases.split(",")]}
    except (ConfigError, ValueError, DeviceUnavailable) as e:
        print(f"geosem bench: error: {e}", file=sys.stderr)
        return 2
    on_cpu = all(r["device"] == "cpu" for r in results["cases"])
    if not args.no_scaling and not on_cpu:
        print("skipping the 2-process scaling figure: it is a CPU (gloo) measurement", file=sys.stderr)
    if not args.no_scaling and on_cpu:
        one = next((r for r in results["cases"] if r["case"] == "demo"), None)
        one = one or time_case("demo", args.steps, args.device)
        two = two_process("demo", args.steps)
        results["scaling_cpu"] = {"one_process": one, "two_processes": two,
                                  "speedup": (two["samples_per_s"] / one["samples_per_s"]) if two else None}
    results["wall_s"] = time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))
    for r in results["cases"]:
        print(f"{r['case']:6s} {r['plan']}: {r['samples_per_s']:.2f} samples/s, step {r['step_s']:.3f} s "
              f"(data {r['data_s']:.3f} s, compute {r['compute_s']:.3f} s), peak {r['peak_mem_mib']:.0f} MiB "
              f"({r['mem_source']})")
    sc = results.get("scaling_cpu")
    if sc and sc["two_processes"]:
        one, two = sc["one_process"]["samples_per_s"], sc["two_processes"]["samples_per_s"]
        print(f"CPU scaling (demo): 1 process {one:.2f} samples/s, 2 processes {two:.2f} samples/s "
              f"(x{sc['speedup']:.2f})")
    print(f"wrote {out}")
    return 0

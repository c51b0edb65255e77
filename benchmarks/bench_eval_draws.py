"""Evaluation time of the demo-size GS-FG^2 with per-sample solver draws (and, optionally, the
one-sample forward of ``eval.sample_forward``), on the CPU.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval_draws.py --data-root data_cache/synth_demo/VIGOR \
        [--samples 48] [--batch 16] [--sample-forward]

A random (seeded) demo model, the test split's first ``--samples`` samples, both solver modes from
one forward per batch (``geosem.train.evaluate.predict_modes``); prints seconds per sample of the
whole loop and of the solver part alone. Run it on an older checkout (``PYTHONPATH=<old tree>``)
for the time before a change: the script only uses functions both have.
"""

from __future__ import annotations

import argparse
import inspect
import time

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-root", required=True)
    p.add_argument("--samples", type=int, default=48)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--sample-forward", action="store_true")
    args = p.parse_args()

    from accelerate import Accelerator

    from geosem.config import load_config
    from geosem.train import build
    from geosem.train import evaluate as ev

    torch.set_num_threads(1)
    cfg = load_config("demo", [f"data.root={args.data_root}", "run.device=cpu", "data.num_workers=0"])
    torch.manual_seed(0)
    model = build.build_model(cfg).eval()
    ds = torch.utils.data.Subset(build.build_dataset(cfg, "test"), range(args.samples))
    acc = Accelerator(cpu=True)
    loader = build.eval_loader(cfg, ds, 1, 0, args.batch)
    batches = [b for b in loader]  # data loading out of the timing
    kw = {"sample_forward": True} if args.sample_forward else {}
    if args.sample_forward and "sample_forward" not in inspect.signature(ev.map_split).parameters:
        raise SystemExit("this checkout has no eval.sample_forward")
    best_total = best_solve = float("inf")
    for _ in range(args.repeats):
        solve = [0.0]
        per_batch = ev.mode_rows(model, 0, ("no_ransac", "ransac"), acc.device)

        def timed(pred, batch, per_batch=per_batch, solve=solve):
            t = time.perf_counter()
            out = per_batch(pred, batch)
            solve[0] += time.perf_counter() - t
            return out

        t0 = time.perf_counter()
        rows = ev.map_split(model, batches, acc, timed, **kw)
        best_total = min(best_total, time.perf_counter() - t0)
        best_solve = min(best_solve, solve[0])
    n = len(rows) // 2
    print(
        f"{n} samples, batch {args.batch}, sample_forward={args.sample_forward}: "
        f"{1e3 * best_total / n:.1f} ms/sample in all, "
        f"solvers (both modes) {1e3 * best_solve / n:.1f} ms/sample "
        f"(best of {args.repeats})"
    )


if __name__ == "__main__":
    main()

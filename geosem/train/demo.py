"""``geosem demo``: the Quickstart's end-to-end run on a CPU in about ten minutes.

1. generate the ``demo`` synthetic set if absent (``geosem.data.synth.generate``);
2. train a small GS-FG^2 (the shipped ``demo`` config) for a few minutes;
3. evaluate it on the test split with and without RANSAC;
4. print the metric table next to a no-learning baseline (tile centre, zero yaw) and, when
   the time budget allows, next to the FG^2-dagger variant trained the same way.

Re-running it resumes / reuses the finished runs under ``runs/demo``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

HELP = "end-to-end demo: synthetic data, train GS-FG^2, evaluate, compare with a baseline"
DEFAULT_CONFIG = "demo"  # a shipped config (configs/demo.yaml)
# FG^2-dagger as the study trains it: FG^2's learned cross-attention lifting (its per-query height
# softmax), the FG^2 objective only (no GeoSem terms)
DAGGER = ["model.lifting=fg2_cross_attention", "model.height_mode=learned_softmax", "loss.geometry=false",
          "loss.semantic=false", "loss.hard_negative=false"]
DAGGER_COST = 3.0  # FG^2-dagger step time / the demo config's (demo size, CPU: 0.87 s vs 0.26 s)


def variant_label(cfg) -> str:
    """``GS-FG2`` for the paper's height weights, else the non-paper mode named."""
    mode = str(cfg.model.height_mode)
    return "GS-FG2" if mode == "radial" else f"GS-FG2 {mode} (non-paper)"


def add_arguments(p) -> None:
    p.add_argument("--config", default=DEFAULT_CONFIG,
                   help="demo config: a shipped config name or a YAML file (default demo)")
    p.add_argument("--out", default="runs/demo", help="folder of the demo runs")
    p.add_argument("--budget-min", type=float, default=20.0,
                   help="skip the FG^2-dagger run when it would not finish within this many minutes")
    p.add_argument("--no-dagger", action="store_true", help="do not train the FG^2-dagger variant")
    p.add_argument("--viz", type=int, default=4, metavar="N",
                   help="figures of N test samples and the error curves per evaluation (0: none)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, full keys")


def baseline_metrics(cfg, split: str = "test") -> dict:
    """Tile centre, zero yaw for every sample (no learning)."""
    from geosem.train.build import build_dataset
    from geosem.train.metrics import metrics_from_rows

    ds = build_dataset(cfg, split)
    rows = []
    for i in range(len(ds)):
        s = ds[i]
        rows.append({"sample_id": s["sample_id"], "gt_east_m": float(s["gt_xy_m"][0]),
                     "gt_north_m": float(s["gt_xy_m"][1]), "gt_yaw_deg": float(s["gt_yaw_deg"]),
                     "pred_east_m": 0.0, "pred_north_m": 0.0, "pred_yaw_deg": 0.0, "ok": 1})
    return metrics_from_rows(rows, kitti=cfg.data.dataset == "kitti")


def train_and_eval(name: str, cfg, out: Path, overrides: list[str], viz: int = 4):
    """Train (or resume) ``<out>/<name>`` and evaluate its best checkpoint on the test split."""
    from geosem.train.cli_train import train_main
    from geosem.train.evaluate import run_evaluation

    run_dir = out / name
    code = train_main(cfg, run_dir, "auto")
    if code != 0:
        raise SystemExit(code)
    return run_evaluation(run_dir, "test", ("no_ransac", "ransac"), overrides=overrides, viz=viz), run_dir


def run(args) -> int:
    from devices import DeviceUnavailable
    from geosem.config import ConfigError, load_config, print_config
    from geosem.train.cli_train import ensure_synthetic
    from geosem.train.metrics import markdown_table

    t0 = time.perf_counter()
    out = Path(args.out)
    try:
        cfg = load_config(args.config, args.overrides)
        if args.print_config:
            print_config(cfg)
            return 0
        ensure_synthetic(cfg)
        t_train = time.perf_counter()
        results = {"baseline (tile centre, zero yaw)": baseline_metrics(cfg)}
        gs, gs_dir = train_and_eval("gs_fg2", cfg, out, args.overrides, args.viz)
        label = variant_label(cfg)
        results.update({f"{label} ({m})": v for m, v in gs.results.items()})
        one_run = time.perf_counter() - t_train
        dirs = [(gs_dir, gs.out)]
        if not args.no_dagger and (time.perf_counter() - t0 + DAGGER_COST * one_run) / 60 <= args.budget_min:
            cfg_dagger = load_config(args.config, args.overrides + DAGGER)
            dagger, d_dir = train_and_eval("fg2_dagger", cfg_dagger, out, args.overrides + DAGGER, args.viz)
            results.update({f"FG2-dagger ({m})": v for m, v in dagger.results.items()})
            dirs.append((d_dir, dagger.out))
        elif not args.no_dagger:
            print(f"skipping FG2-dagger: it would not finish within --budget-min {args.budget_min}",
                  file=sys.stderr)
    except (ConfigError, ValueError, FileNotFoundError, DeviceUnavailable) as e:
        print(f"geosem demo: error: {e}", file=sys.stderr)
        return 2
    table = markdown_table(results)
    (out / "results.md").write_text(table)
    print("\n" + table)
    for d, ev in dirs:
        print(f"{d.name}: checkpoints {d / 'checkpoints'}, metrics and figures {ev}, "
              f"TensorBoard: tensorboard --logdir {d / 'tb'}")
    print(f"table written to {out / 'results.md'}; total {(time.perf_counter() - t0) / 60:.1f} min")
    return 0

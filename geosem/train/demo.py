"""``geosem demo``: the Quickstart's end-to-end run on a CPU in about ten minutes.

1. generate the ``demo`` synthetic set if absent (``geosem.data.synth.generate``);
2. train a small GS-FG^2 (the shipped ``demo`` config) for a few minutes;
3. evaluate it on the test split with and without RANSAC;
4. print the metric table next to a no-learning baseline (tile centre, zero yaw) and, when
   the time budget allows, next to the FG^2-dagger variant trained the same way.

Before training it times a few steps of each variant on this machine (:func:`measure_step_costs`)
and says what it will train and about how long that takes; FG^2-dagger is trained when the time
spent so far plus the GS-FG^2 run scaled by the measured step-time ratio fits ``--budget-min``.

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
TIMED_STEPS = 3  # training steps timed per variant before the demo starts (after one warm-up step)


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


def measure_step_costs(config: str, overrides: list[str], dagger: bool) -> dict[str, dict]:
    """``{"gs_fg2": timing, "fg2_dagger": timing}`` (:func:`geosem.train.cli_bench.time_steps`:
    ``step_s``, ``total_steps``, ...) of a few training steps of each variant on this machine."""
    from geosem.config import load_config
    from geosem.train.cli_bench import TIMING, time_steps

    variants = {"gs_fg2": []} | ({"fg2_dagger": DAGGER} if dagger else {})
    return {name: time_steps(load_config(config, overrides + extra + TIMING), TIMED_STEPS, warmup=1,
                             quiet=True) for name, extra in variants.items()}


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


def announce(label: str, config: str, costs: dict[str, dict], budget_min: float) -> None:
    """What the demo will train and the estimated time, before it starts (stderr)."""
    gs = costs["gs_fg2"]
    print(f"geosem demo: training {label} (config {config}, {gs['total_steps']} steps, {gs['plan']}, "
          f"on {gs['device']}): {gs['step_s']:.2f} s/step measured, about "
          f"{_duration(gs['step_s'] * gs['total_steps'])} of training plus validation and evaluation",
          file=sys.stderr)
    if "fg2_dagger" in costs:
        d = costs["fg2_dagger"]
        print(f"geosem demo: then FG2-dagger if the demo stays within --budget-min {budget_min:g}: "
              f"{d['step_s']:.2f} s/step measured, x{d['step_s'] / gs['step_s']:.1f} GS-FG2's, about "
              f"{_duration(d['step_s'] * d['total_steps'])} of training (decided when GS-FG2 is done)",
              file=sys.stderr)


def train_and_eval(name: str, cfg, out: Path, overrides: list[str], viz: int = 4):
    """Train (or resume) ``<out>/<name>`` and evaluate its best checkpoint on the test split."""
    from geosem.train.cli_train import train_main
    from geosem.train.evaluate import run_evaluation

    run_dir = out / name
    code = train_main(cfg, run_dir, "auto")
    if code != 0:
        raise SystemExit(code)
    return run_evaluation(run_dir, "test", ("no_ransac", "ransac"), overrides=overrides, viz=viz), run_dir


def tensorboard_command() -> str:
    """``tensorboard`` when it is on PATH, else the one beside this Python (an inactive .venv)."""
    import shutil

    beside = Path(sys.executable).parent / "tensorboard"
    return "tensorboard" if shutil.which("tensorboard") or not beside.is_file() else str(beside)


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
        label = variant_label(cfg)
        data = f"the synthetic '{cfg.data.synth_preset}' set" if cfg.data.synth_preset else cfg.data.root
        print(f"geosem demo: {label}{'' if args.no_dagger else ' and FG2-dagger'} on {data}; "
              f"generating it if absent, then timing {TIMED_STEPS} training steps of each for the "
              f"estimate", file=sys.stderr)
        ensure_synthetic(cfg)
        costs = measure_step_costs(args.config, args.overrides, not args.no_dagger)
        announce(label, str(args.config), costs, args.budget_min)
        t_train = time.perf_counter()
        results = {"baseline (tile centre, zero yaw)": baseline_metrics(cfg)}
        gs, gs_dir = train_and_eval("gs_fg2", cfg, out, args.overrides, args.viz)
        results.update({f"{label} ({m})": v for m, v in gs.results.items()})
        # the GS-FG2 run as measured (a reused finished run: its estimate from the timed steps)
        gs_cost = costs["gs_fg2"]
        one_run = max(time.perf_counter() - t_train, gs_cost["step_s"] * gs_cost["total_steps"])
        dirs = [(gs_dir, gs.out)]
        ratio = costs["fg2_dagger"]["step_s"] / costs["gs_fg2"]["step_s"] if not args.no_dagger else 0.0
        if not args.no_dagger and (time.perf_counter() - t0 + ratio * one_run) / 60 <= args.budget_min:
            cfg_dagger = load_config(args.config, args.overrides + DAGGER)
            dagger, d_dir = train_and_eval("fg2_dagger", cfg_dagger, out, args.overrides + DAGGER, args.viz)
            results.update({f"FG2-dagger ({m})": v for m, v in dagger.results.items()})
            dirs.append((d_dir, dagger.out))
        elif not args.no_dagger:
            print(f"skipping FG2-dagger: at x{ratio:.1f} the GS-FG2 run ({one_run / 60:.1f} min) it would "
                  f"not finish within --budget-min {args.budget_min:g} (geosem demo --budget-min N adds it "
                  f"later)", file=sys.stderr)
    except (ConfigError, ValueError, FileNotFoundError, DeviceUnavailable) as e:
        print(f"geosem demo: error: {e}", file=sys.stderr)
        return 2
    table = markdown_table(results)
    (out / "results.md").write_text(table)
    print("\n" + table)
    for d, ev in dirs:
        print(f"{d.name}: checkpoints {d / 'checkpoints'}, metrics and figures {ev}, "
              f"TensorBoard: {tensorboard_command()} --logdir {d / 'tb'}")
    print(f"table written to {out / 'results.md'}; total {(time.perf_counter() - t0) / 60:.1f} min")
    return 0

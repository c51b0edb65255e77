"""``geosem eval``: evaluate a checkpoint on a split, with and without RANSAC.

``--checkpoint`` takes a checkpoint folder (``<run>/checkpoints/step_<N>`` or ``best``) or a run
directory (its ``best/``, else its latest checkpoint). ``--split`` takes the dataset's own split
names (KITTI: ``test1`` same area, ``test2`` cross area; ``test`` picks one by ``data.area``).
Writes into ``--out`` (default ``<run>/eval/<checkpoint>_<split>/``, outside the checkpoint
folders that training rotates): ``metrics.json`` (one entry per RANSAC mode), ``metrics.md``
(a markdown table), ``<mode>/predictions.csv`` with one row per sample (failed solves included,
``ok = 0``, tile-centre / zero-yaw fallback) and, with ``--viz N``, ``error_curves.png`` and N
per-sample figures under ``samples/``. The functions live in :mod:`geosem.train.evaluate`.
"""

from __future__ import annotations

import sys
from pathlib import Path

HELP = "evaluate a checkpoint on a split (metrics.json, metrics.md, predictions.csv, figures)"
MODES = {"on": ("ransac",), "off": ("no_ransac",), "both": ("no_ransac", "ransac")}


# the evaluation functions' historical home: re-exported lazily (importing them imports torch)
_EXPORTS = ("evaluate_checkpoint", "evaluate_rows", "load_eval_config", "load_eval_model", "read_predictions",
            "run_evaluation", "write_predictions")


def __getattr__(name: str):
    if name in _EXPORTS:
        from geosem.train import evaluate

        return getattr(evaluate, name)
    raise AttributeError(f"module 'geosem.train.cli_eval' has no attribute '{name}'")


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True, metavar="PATH",
                   help="checkpoint folder (<run>/checkpoints/step_<N> or best) or a run directory "
                        "(picks its checkpoints/best, else the latest checkpoint)")
    p.add_argument("--split", default="test",
                   help="the dataset's split: train | val | test (KITTI also test1 = same area, "
                        "test2 = cross area; its test follows data.area). Folders and logs name the "
                        "split as evaluated: test_same / test_cross (VIGOR, DReSS-D), test1 / test2")
    p.add_argument("--ransac", default="both", choices=tuple(MODES))
    p.add_argument("--out", default=None, help="output folder (default <run>/eval/<checkpoint>_<split>)")
    p.add_argument("--viz", type=int, default=0, metavar="N",
                   help="also write error_curves.png and N per-sample figures (samples/*.png)")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved config (the checkpoint's, with the overrides) and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides on top of the checkpoint's config (data.root=..., eval.*)")


def run(args) -> int:
    from devices import DeviceUnavailable
    from geosem.config import ConfigError, print_config
    from geosem.train.evaluate import load_eval_config, resolve_checkpoint, run_evaluation
    from geosem.train.runlog import setup_text_log

    try:
        if args.print_config:
            print_config(load_eval_config(resolve_checkpoint(args.checkpoint), args.overrides))
            return 0
        setup_text_log(None, True)
        outcome = run_evaluation(Path(args.checkpoint), args.split, MODES[args.ransac], args.out,
                                 args.overrides, viz=args.viz)
    except (ConfigError, ValueError, OSError, DeviceUnavailable) as e:
        print(f"geosem eval: error: {e}", file=sys.stderr)
        return 2
    out = outcome.out
    md = out / "metrics.md"
    if md.is_file():
        print(md.read_text())
        extra = f", {len(outcome.figures)} figures" if outcome.figures else ""
        print(f"wrote {out / 'metrics.json'}, {md}, <mode>/predictions.csv{extra} under {out}")
    return 0

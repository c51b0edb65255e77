"""Validation learning curves of training runs, from their ``train.log``: a table and a figure.

    python benchmarks/learning_curves.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--out fig.png]

Each run's ``validation at step N: mean localisation error X m, median Y m, mean yaw error Z deg``
lines (written every ``train.val_every`` steps) give one curve; resumed runs repeat no step (the
last line for a step wins). Prints a Markdown table (median / mean metres per step) and, with
``--out``, draws the median curves (docs/study.md's learning-curve figure).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

LINE = re.compile(r"validation at step (\d+): mean localisation error ([\d.]+) m, median ([\d.]+) m, "
                  r"mean yaw error ([\d.]+) deg")


def curve(run_dir: Path) -> dict[int, tuple[float, float, float]]:
    """``step -> (mean m, median m, mean yaw deg)`` from ``run_dir/train.log``."""
    log = run_dir / "train.log"
    if not log.is_file():
        raise FileNotFoundError(f"{log}: no train.log (is {run_dir} a run directory?)")
    out = {}
    for line in log.read_text(errors="replace").splitlines():
        m = LINE.search(line)
        if m:
            out[int(m.group(1))] = (float(m.group(2)), float(m.group(3)), float(m.group(4)))
    return dict(sorted(out.items()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", metavar="LABEL=RUN_DIR")
    p.add_argument("--out", default=None, help="PNG of the median curves")
    args = p.parse_args(argv)
    curves = {}
    for item in args.runs:
        label, sep, path = item.partition("=")
        if not sep:
            p.error(f"expected LABEL=RUN_DIR, got {item!r}")
        curves[label] = curve(Path(path))
    steps = sorted({s for c in curves.values() for s in c})
    print("| step | " + " | ".join(f"{k} median / mean (m), yaw (deg)" for k in curves) + " |")
    print("| ---: | " + " | ".join("---" for _ in curves) + " |")
    for s in steps:
        cells = [f"{c[s][1]:.2f} / {c[s][0]:.2f}, {c[s][2]:.1f}" if s in c else "" for c in curves.values()]
        print(f"| {s} | " + " | ".join(cells) + " |")
    if args.out:
        from geosem import viz

        fig, axes = viz.figure(size=(6.0, 4.0))
        ax = axes[0, 0]
        for label, c in curves.items():
            ax.plot(list(c), [v[1] for v in c.values()], marker="o", label=label)
        ax.set_xlabel("training step")
        ax.set_ylabel("validation median localisation error (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        print(f"wrote {viz.save(fig, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``geosem compare DIR_A DIR_B``: paired bootstrap of ``A - B`` for every per-sample metric.

``DIR_*`` are folders of ``geosem eval`` (or one of its mode folders) or of ``geosem diagnose``,
evaluated on the same samples (matched on sample id; different sample sets are refused). Prints
a markdown table and writes ``compare.json`` / ``compare.md`` into ``--out`` (default beside the
inputs, never inside them: ``<parent of DIR_A>/compare_<DIR_A name>_vs_<DIR_B label>``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HELP = "paired bootstrap (95 percent CI) of the per-sample metric differences between two evaluated runs"


def add_arguments(p) -> None:
    p.add_argument("dir_a", help="eval / diagnose folder of run A")
    p.add_argument("dir_b", help="eval / diagnose folder of run B (the reference: differences are A - B)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples (>= 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the resampling")
    p.add_argument("--metric", action="append", default=None,
                   help="only this metric (<source>/<metric>, e.g. ransac/loc_m); repeatable")
    p.add_argument("--out", default=None,
                   help="output folder (default beside DIR_A: <its parent>/compare_<DIR_A name>_vs_<DIR_B>)")


def slug(path: Path, parts: int = 3) -> str:
    """A file-name-safe label of the last ``parts`` components of ``path``."""
    tail = "_".join(Path(path).resolve().parts[-parts:])
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in tail)


def default_out(a: Path, b: Path) -> Path:
    """Beside the inputs, not inside either: ``<parent of A>/compare_<A name>_vs_<B label>``."""
    a = Path(a).resolve()
    return a.parent / f"compare_{slug(a, 1)}_vs_{slug(b)}"


def run(args) -> int:
    from geosem.analysis.compare import compare_folders, markdown

    a, b = Path(args.dir_a), Path(args.dir_b)
    try:
        res = compare_folders(a, b, args.resamples, args.seed, args.metric)
    except (ValueError, FileNotFoundError) as e:
        print(f"geosem compare: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else default_out(a, b)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(res)
    meta = {"a": str(a), "b": str(b), "difference": "A - B", "resamples": args.resamples, "seed": args.seed}
    (out / "compare.json").write_text(json.dumps({"meta": meta, "metrics": res}, indent=1))
    (out / "compare.md").write_text(f"A = {a}\n\nB = {b}\n\n" + table)
    print(f"A = {a}\nB = {b}\n\n{table}\nwrote {out / 'compare.json'} and {out / 'compare.md'}")
    return 0

"""``geosem diagnose``: GT-aligned BEV correspondence localisation of a checkpoint on a split.

``--checkpoint`` takes a checkpoint folder or a run directory (its ``best/``, else its latest
checkpoint), as ``geosem eval``. Writes into ``--out`` (default
``<run>/diagnose/<checkpoint>_<split>/``): ``diagnose.csv`` (one row per
sample, keyed by ``sample_id``; :data:`geosem.analysis.diagnose.CSV_COLUMNS`), ``cells.npz``
(the error of every used cell, in CSV row order, for the pooled median), ``summary.json`` /
``summary.md`` (cell-pooled figures, :func:`geosem.analysis.diagnose.summarize`) and, with
``--viz K``, ``samples/<index>_<sample id>.png`` for the first K samples (the names of
``geosem eval --viz``).
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

HELP = "GT-aligned BEV correspondence localisation diagnostic of a checkpoint (diagnose.csv, summary)"


def add_arguments(p) -> None:
    p.add_argument("--checkpoint", required=True,
                   help="checkpoint folder (<run>/checkpoints/step_<N> or best) or a run directory")
    p.add_argument("--split", default="val", help="the dataset's split (default val, as the paper)")
    p.add_argument("--max-samples", type=int, default=0, help="> 0: the first N samples of the split only")
    p.add_argument("--out", default=None, help="output folder (default <run>/diagnose/<checkpoint>_<split>)")
    p.add_argument("--viz", type=int, default=0, metavar="K",
                   help="write a figure of each of the first K samples")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides on top of the checkpoint's config (data.root=..., eval.*)")


def _fmt(v):
    return "nan" if isinstance(v, float) and math.isnan(v) else v


def write_csv(path: Path, rows: list[dict]) -> None:
    from geosem.analysis.diagnose import CSV_COLUMNS

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in CSV_COLUMNS})


def read_csv(path: Path) -> list[dict]:
    """Rows of ``diagnose.csv``: ``sample_id`` a string, counts ints, the rest floats."""
    ints = ("n_cells", "n_valid_grd", "n_used", "n_cols_valid", "n_cols_low_mass")
    with open(path, newline="") as f:
        return [{k: v if k == "sample_id" else int(v) if k.startswith("n_") or k in ints else float(v)
                 for k, v in r.items()} for r in csv.DictReader(f)]


def write_cells(path: Path, rows: list[dict]) -> None:
    import numpy as np

    err = np.concatenate([r["_err"] for r in rows]) if rows else np.zeros(0, np.float32)
    np.savez_compressed(path, err_m=err.astype(np.float32), n_used=np.array([r["n_used"] for r in rows]),
                        sample_id=np.array([r["sample_id"] for r in rows]))


def read_cells(path: Path):
    import numpy as np

    with np.load(path) as z:
        return z["err_m"]


def load_summary(out: Path) -> dict:
    """The summary recomputed from ``diagnose.csv`` (+ ``cells.npz`` for the median)."""
    from geosem.analysis.diagnose import summarize

    cells = out / "cells.npz"
    return summarize(read_csv(out / "diagnose.csv"), read_cells(cells) if cells.is_file() else None)


def _safe_name(sample_id: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in sample_id)


SAMPLE_KEYS = ("sat", "grd", "sat_mpp", "gt_xy_m", "gt_yaw_deg")


def _per_batch(cfg, out: Path, viz_k: int):
    from geosem.analysis.diagnose import batch_rows
    from geosem.analysis.figures import diagnose_figure

    def per_batch(pred, batch) -> list[dict]:
        rows, ctx, c = batch_rows(pred, batch, cfg)
        for i, r in enumerate(rows):
            if r["_index"] < viz_k:
                sample = {k: batch[k][i].detach().cpu() for k in SAMPLE_KEYS}
                sample.update(sample_id=r["sample_id"], desc_grd=pred["desc_grd"][i],
                              desc_sat=pred["desc_sat"][i],
                              mass=pred["weights"][i].float().sum(-1).cpu() if "weights" in pred else None)
                name = f"{r['_index']:05d}_{_safe_name(r['sample_id'])}.png"
                diagnose_figure(out / "samples" / name, sample, ctx, c, i)
        return rows

    return per_batch


def diagnose_checkpoint(ckpt: Path, split: str = "val", max_samples: int = 0, out: Path | None = None,
                        viz_k: int = 0, overrides: list[str] | None = None) -> tuple[dict, Path]:
    """Run the diagnostic, write the files; ``(summary recomputed from the files, out folder)``."""
    import torch

    from geosem.analysis.diagnose import markdown
    from geosem.train import build
    from geosem.train.evaluate import (
        check_split,
        checkpoint_label,
        load_eval_config,
        load_eval_model,
        map_split,
        resolve_checkpoint,
        run_dir_of,
        split_name,
    )

    ckpt = resolve_checkpoint(ckpt)
    check_split(load_eval_config(ckpt, overrides or []), split)
    cfg, acc, model = load_eval_model(ckpt, overrides)
    dataset = build.build_dataset(cfg, split)
    name = split_name(cfg, dataset, split)
    if max_samples > 0:
        dataset = torch.utils.data.Subset(dataset, range(min(max_samples, len(dataset))))
    loader = build.eval_loader(cfg, dataset, acc.num_processes, acc.process_index, cfg.eval.batch_size,
                               pin=build.pin_memory_for(acc.device))
    out = Path(out) if out else run_dir_of(ckpt) / "diagnose" / f"{checkpoint_label(ckpt)}_{name}"
    rows = map_split(model, loader, acc, _per_batch(cfg, out, viz_k))
    if len(rows) != len(dataset):
        raise RuntimeError(f"the diagnostic produced {len(rows)} rows for {len(dataset)} samples")
    if acc.is_main_process:
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "diagnose.csv", rows)
        write_cells(out / "cells.npz", rows)
        summary = load_summary(out)
        meta = {"checkpoint": str(ckpt), "split": name, "max_samples": max_samples,
                "dataset": cfg.data.dataset}
        (out / "summary.json").write_text(json.dumps({**summary, "meta": meta}, indent=1))
        label = f"{run_dir_of(ckpt).name}/{checkpoint_label(ckpt)} {name}"
        (out / "summary.md").write_text(markdown({label: summary}))
    acc.wait_for_everyone()
    return load_summary(out), out


def run(args) -> int:
    from devices import DeviceUnavailable
    from geosem.config import ConfigError

    try:
        _, out = diagnose_checkpoint(Path(args.checkpoint), args.split, args.max_samples, args.out, args.viz,
                                     args.overrides)
    except (ConfigError, ValueError, FileNotFoundError, DeviceUnavailable) as e:
        print(f"geosem diagnose: error: {e}", file=sys.stderr)
        return 2
    print((out / "summary.md").read_text())
    print(f"wrote {out / 'diagnose.csv'}, {out / 'summary.json'}" + (f" and figures under {out / 'samples'}"
                                                                    if args.viz else ""))
    return 0

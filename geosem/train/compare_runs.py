"""``geosem compare-runs RUN_A RUN_B``: how far two runs differ (weights, loss curves, metrics).

A run is a run directory (its latest checkpoint is used, or ``--step``) or a checkpoint
directory (``.../checkpoints/step_XXXXXXXX``). Reported:

One sign convention with ``geosem compare``: B is the reference and every difference is
``A - B``; relative differences are relative to B.

- **weights**, per tensor group (the top-level module of the parameter name: ``encoder``,
  ``lifter``, ``ground``, ...): the largest absolute difference, the largest relative difference
  ``max|a - b| / max|b|`` of a tensor, and the tensor where it is; tensors present in one run
  only are listed;
- **loss curves**: every ``train/loss/*`` scalar both runs logged to TensorBoard (``<run>/tb``),
  at the steps both logged: the largest absolute and relative difference and the step;
- **metrics**: every numeric metric of the checkpoint's ``geosem eval`` folder on ``--split``
  (``<run>/eval/<checkpoint>_<split>/metrics.json``; ``--evaluate`` runs the evaluation, without
  RANSAC, where it is missing), per RANSAC mode, in ``geosem compare``'s columns (``metric | A |
  B | A - B | 95 % CI | excludes 0 | samples``); the mean localisation and yaw errors get a
  paired bootstrap 95 % interval of A - B over the samples (``geosem.analysis.bootstrap``, from
  the two ``predictions.csv``). Without an evaluation folder the report says which run lacks one.

``--json PATH`` also writes the report as JSON. Exit status 0; 2 when a run cannot be read.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

HELP = "compare two runs: weight differences per tensor group, loss curves, evaluation metrics"


def add_arguments(p) -> None:
    p.add_argument("run_a", help="run directory or checkpoint directory")
    p.add_argument("run_b",
                   help="run directory or checkpoint directory (the reference: differences are A - B)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step of both runs (default: latest)")
    p.add_argument("--split", default="test", help="evaluation split to compare (default test)")
    p.add_argument("--evaluate", action="store_true",
                   help="run `geosem eval --ransac off` on a checkpoint whose metrics are missing")
    p.add_argument("--json", default=None, help="also write the report as JSON here")


# ---- locating ---------------------------------------------------------------------------------
def resolve_checkpoint(path: Path, step: int | None = None) -> tuple[Path, Path | None]:
    """``(checkpoint dir, run dir or None)`` of a run or checkpoint directory."""
    from geosem.train.checkpoint import latest_checkpoint, step_dir

    path = Path(path)
    if (path / "model.safetensors").is_file():
        run = path.parent.parent if path.parent.name == "checkpoints" else None
        return path, run
    if not (path / "checkpoints").is_dir():
        raise FileNotFoundError(f"{path}: neither a run directory (no checkpoints/) nor a checkpoint "
                                "(no model.safetensors)")
    ckpt = step_dir(path / "checkpoints", step) if step is not None else latest_checkpoint(path)
    if ckpt is None or not (ckpt / "model.safetensors").is_file():
        raise FileNotFoundError(f"{path}: no complete checkpoint" + (f" at step {step}" if step else ""))
    return ckpt, path


# ---- weights ----------------------------------------------------------------------------------
def tensor_group(name: str) -> str:
    return name.split(".", 1)[0]


def weight_differences(a: dict, b: dict) -> dict:
    """Per group: ``max_abs``, ``max_rel``, ``worst`` tensor, ``tensors``; plus ``only_a/only_b``."""
    groups: dict[str, dict] = {}
    for k in sorted(set(a) & set(b)):
        ta, tb = a[k].double(), b[k].double()
        if ta.shape != tb.shape:
            raise ValueError(f"tensor {k}: shape {tuple(ta.shape)} in A, {tuple(tb.shape)} in B")
        diff = float((ta - tb).abs().max()) if ta.numel() else 0.0
        scale = float(tb.abs().max()) if tb.numel() else 0.0
        rel = diff / scale if scale > 0 else (0.0 if diff == 0 else math.inf)
        g = groups.setdefault(tensor_group(k), {"max_abs": 0.0, "max_rel": 0.0, "worst": "", "tensors": 0})
        g["tensors"] += 1
        g["max_abs"] = max(g["max_abs"], diff)
        if rel > g["max_rel"] or not g["worst"]:
            g["max_rel"], g["worst"] = rel, k
    return {"groups": groups, "only_a": sorted(set(a) - set(b)), "only_b": sorted(set(b) - set(a))}


def _weights(ckpt: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(ckpt / "model.safetensors"))


# ---- loss curves ------------------------------------------------------------------------------
def loss_curves(run: Path | None) -> dict[str, dict[int, float]]:
    """``{tag: {step: value}}`` of the ``train/loss/*`` scalars under ``<run>/tb`` (empty if none)."""
    if run is None or not (run / "tb").is_dir():
        return {}
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: {e.step: e.value for e in acc.Scalars(tag)}
            for tag in acc.Tags().get("scalars", []) if tag.startswith("train/loss/")}


def curve_differences(ca: dict, cb: dict) -> dict[str, dict]:
    out = {}
    for tag in sorted(set(ca) & set(cb)):
        steps = sorted(set(ca[tag]) & set(cb[tag]))
        if not steps:
            continue
        diffs = [(abs(ca[tag][s] - cb[tag][s]), s) for s in steps]
        d, s = max(diffs)
        rel = max(abs(ca[tag][t] - cb[tag][t]) / max(abs(cb[tag][t]), 1e-30) for t in steps)
        out[tag] = {"steps": len(steps), "max_abs": d, "at_step": s, "max_rel": rel}
    return out


# ---- metrics ----------------------------------------------------------------------------------
def eval_dir(ckpt: Path, split: str, evaluate: bool) -> Path | None:
    """The evaluation folder of ``ckpt`` on ``split`` (``geosem eval``'s default,
    ``<run>/eval/<checkpoint label>_<split name>``; the split name may carry a suffix such as
    ``test_cross``); evaluated without RANSAC first when missing and ``evaluate``."""
    from geosem.train.evaluate import checkpoint_label, default_eval_dir, run_dir_of

    exact = default_eval_dir(ckpt, split)
    found = [exact] + sorted((run_dir_of(ckpt) / "eval").glob(f"{checkpoint_label(ckpt)}_{split}_*"))
    found = [d for d in found if (d / "metrics.json").is_file()]
    if found:
        return found[0]
    if not evaluate:
        return None
    from geosem.train.evaluate import run_evaluation

    return run_evaluation(ckpt, split, ("no_ransac",), progress=False).out


def eval_metrics(d: Path | None) -> dict[str, dict]:
    """``{mode: {metric: value}}`` of ``<d>/metrics.json`` (empty without one)."""
    if d is None or not (d / "metrics.json").is_file():
        return {}
    data = json.loads((d / "metrics.json").read_text())
    return {m: v for m, v in data.items() if m != "meta" and isinstance(v, dict)}


def per_sample_errors(path: Path) -> dict[str, tuple[float, float]]:
    """``{sample_id: (localisation error m, yaw error deg)}`` of a ``predictions.csv``."""
    import numpy as np

    from geosem.train.evaluate import read_predictions

    out = {}
    for r in read_predictions(path):
        loc = float(np.hypot(float(r["pred_east_m"]) - float(r["gt_east_m"]),
                             float(r["pred_north_m"]) - float(r["gt_north_m"])))
        d = abs(float(r["pred_yaw_deg"]) - float(r["gt_yaw_deg"])) % 360.0
        out[r["sample_id"]] = (loc, min(d, 360.0 - d))
    return out


def error_intervals(da: Path | None, db: Path | None) -> dict[str, dict]:
    """Per RANSAC mode: A - B of the mean localisation / yaw error with its paired bootstrap
    95 % interval (``geosem.analysis.bootstrap``) over the samples both runs predicted."""
    from geosem.analysis.bootstrap import paired_bootstrap

    out: dict[str, dict] = {}
    if da is None or db is None:
        return out
    for mode in ("no_ransac", "ransac"):
        pa, pb = (d / mode / "predictions.csv" for d in (da, db))
        if not (pa.is_file() and pb.is_file()):
            continue
        ea, eb = per_sample_errors(pa), per_sample_errors(pb)
        ids = sorted(set(ea) & set(eb))
        if not ids:
            continue
        for i, name in enumerate(("loc_mean_m", "ori_mean_deg")):
            d = paired_bootstrap([ea[k][i] for k in ids], [eb[k][i] for k in ids])
            out.setdefault(mode, {})[name] = {"a_minus_b": d.diff, "ci95": [d.ci_low, d.ci_high],
                                              "excludes_zero": d.excludes_zero(), "n_samples": d.n_samples}
    return out


def metric_differences(ma: dict, mb: dict) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for mode in sorted(set(ma) & set(mb)):
        for k in sorted(set(ma[mode]) & set(mb[mode])):
            a, b = ma[mode][k], mb[mode][k]
            if isinstance(a, (int, float)) and isinstance(b, (int, float)):
                out.setdefault(mode, {})[k] = {"a": a, "b": b, "a_minus_b": a - b}
    return out


# ---- report -----------------------------------------------------------------------------------
def compare_runs(run_a: Path, run_b: Path, step: int | None = None, split: str = "test",
                 evaluate: bool = False) -> dict:
    (ca, ra), (cb, rb) = resolve_checkpoint(run_a, step), resolve_checkpoint(run_b, step)
    da, db = eval_dir(ca, split, evaluate), eval_dir(cb, split, evaluate)
    return {
        "a": str(ca), "b": str(cb),
        "weights": weight_differences(_weights(ca), _weights(cb)),
        "loss_curves": curve_differences(loss_curves(ra), loss_curves(rb)),
        "metrics": metric_differences(eval_metrics(da), eval_metrics(db)),
        "intervals": error_intervals(da, db),
        "eval_dirs": [str(da) if da else None, str(db) if db else None],
        "split": split,
        "difference": "A - B",
    }


def format_report(rep: dict) -> str:
    lines = [f"A: {rep['a']}", f"B: {rep['b']}", "", "weights (per tensor group)",
             f"  {'group':<14}{'tensors':>8}{'max |a-b|':>13}{'max rel':>11}  worst tensor"]
    for g, d in rep["weights"]["groups"].items():
        lines.append(f"  {g:<14}{d['tensors']:>8}{d['max_abs']:>13.3e}{d['max_rel']:>11.3e}  {d['worst']}")
    for side in ("only_a", "only_b"):
        if rep["weights"][side]:
            lines.append(f"  {side.replace('_', ' in ')}: {', '.join(rep['weights'][side])}")
    lines += ["", "loss curves (TensorBoard train/loss/*, common steps)"]
    if not rep["loss_curves"]:
        lines.append("  none in common")
    for tag, d in rep["loss_curves"].items():
        lines.append(f"  {tag:<28} {d['steps']:>4} steps  max |a-b| {d['max_abs']:.3e} at step {d['at_step']}"
                     f"  max rel {d['max_rel']:.3e}")
    lines += [""] + metric_lines(rep)
    return "\n".join(lines)


def metric_lines(rep: dict) -> list[str]:
    """The metrics section: ``geosem compare``'s columns per RANSAC mode, or which run has no
    evaluation folder (never a ``None``)."""
    da, db = rep["eval_dirs"]
    if da is None or db is None:
        lacking = " and ".join(f"{side} ({rep[side.lower()]})"
                               for side, d in (("A", da), ("B", db)) if d is None)
        return [f"metrics ({rep['split']}): no evaluation folder for {lacking}; run `geosem eval` on the "
                f"checkpoint, or pass --evaluate"]
    lines = [f"metrics ({rep['split']}): A = {da}, B = {db}"]
    if not rep["metrics"]:
        return lines + ["  none in common"]
    for mode, ms in rep["metrics"].items():
        iv = rep.get("intervals", {}).get(mode, {})
        lines += ["", f"{mode}:", "| metric | A | B | A - B | 95 % CI | excludes 0 | samples |",
                  "| --- | ---: | ---: | ---: | --- | --- | ---: |"]
        for k, d in ms.items():
            ci, excl, n = "", "", ""
            if k in iv:
                lo, hi = iv[k]["ci95"]
                excl = "yes" if iv[k]["excludes_zero"] else "no"
                ci, n = f"[{lo:+.4g}, {hi:+.4g}]", iv[k]["n_samples"]
            lines.append(f"| {k} | {d['a']:.4g} | {d['b']:.4g} | {d['a_minus_b']:+.4g} | {ci} | {excl} "
                         f"| {n} |")
    return lines


def run(args) -> int:
    try:
        rep = compare_runs(Path(args.run_a), Path(args.run_b), args.step, args.split, args.evaluate)
    except (FileNotFoundError, ValueError) as e:
        print(f"geosem compare-runs: {e}")
        return 2
    print(format_report(rep))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    return 0

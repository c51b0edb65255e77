"""The study's report: mean +- std over seeds, paired-bootstrap intervals against the reference,
cumulative error curves and bar charts (``study.json``, ``study.md``, ``fig_*.png``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from geosem.analysis.study_config import RANSAC_MODES, StudyConfig, diagnose_dir, eval_dir

POSE_KEYS = (
    "loc_mean_m",
    "loc_median_m",
    "ori_mean_deg",
    "ori_median_deg",
    "recall_1m_5deg",
    "recall_3m_10deg",
    "recall_5m_20deg",
    "n_failed",
)
DIAG_KEYS = (
    "valid_cell_ratio",
    "corr_err_mean_m",
    "corr_err_median_m",
    "corr_1m_pct",
    "corr_3m_pct",
    "corr_5m_pct",
    "chance_3m_pct",
    "low_mass_col_frac",
    "mean_col_mass",
)
# per-sample metrics whose difference is bootstrapped (if present): <source>/<metric>
BOOT_POSE = ("loc_m", "ori_deg", "recall_1m_5deg", "recall_3m_10deg", "recall_5m_20deg")
BOOT_DIAG = ("corr_err_m", "corr_1m_pct", "corr_3m_pct", "corr_5m_pct")


def _label(v) -> str:
    return v.label or v.name


def mean_std(values: list[float]) -> dict:
    a = np.array([v for v in values if v is not None and not math.isnan(v)], dtype=np.float64)
    return {
        "mean": float(a.mean()) if a.size else float("nan"),
        "std": float(a.std(ddof=1)) if a.size > 1 else float("nan"),
        "n": int(a.size),
    }


def run_results(study: StudyConfig, run) -> dict:
    """Figures of one run: ``{'eval': {ckpt: {mode: metrics}}, 'diagnose': {ckpt: summary}, 'stages'}``."""
    out: dict = {
        "variant": run.variant.name,
        "seed": run.seed,
        "dir": str(run.dir),
        "eval": {},
        "diagnose": {},
    }
    for kind in study.eval.checkpoints:
        m = json.loads((eval_dir(study, run, kind) / "metrics.json").read_text())
        out["eval"][kind] = {mode: m[mode] for mode in RANSAC_MODES[study.eval.ransac]}
    if study.diagnose.enabled:
        for kind in study.diagnose.checkpoints:
            s = json.loads((diagnose_dir(study, run, kind) / "summary.json").read_text())
            out["diagnose"][kind] = {k: s[k] for k in DIAG_KEYS}
    out["stages"] = json.loads((run.dir / "study_run.json").read_text())["stages"]
    return out


def aggregate(study: StudyConfig, results: list[dict]) -> dict:
    """``{variant: {'eval': {ckpt: {mode: {metric: mean/std/n}}}, 'diagnose': {ckpt: {...}}}}``."""
    agg: dict = {}
    for v in study.variants:
        mine = [r for r in results if r["variant"] == v.name]
        ev = {
            kind: {
                mode: {
                    k: mean_std([r["eval"][kind][mode].get(k, float("nan")) for r in mine]) for k in POSE_KEYS
                }
                for mode in RANSAC_MODES[study.eval.ransac]
            }
            for kind in study.eval.checkpoints
        }
        dg = (
            {
                kind: {k: mean_std([r["diagnose"][kind][k] for r in mine]) for k in DIAG_KEYS}
                for kind in study.diagnose.checkpoints
            }
            if study.diagnose.enabled
            else {}
        )
        agg[v.name] = {"label": _label(v), "seeds": [r["seed"] for r in mine], "eval": ev, "diagnose": dg}
    return agg


def _stacked(study: StudyConfig, runs_v, runs_ref, folder_fn, kind: str, name: str):
    """``[S, n]`` values / weights of metric ``name`` of the paired seeds, columns by sample id."""
    from geosem.analysis.compare import common_ids, folder_metrics

    by_seed_ref = {r.seed: r for r in runs_ref}
    xs, ws, xr, wr, ids0 = [], [], [], [], None
    for run in runs_v:
        ref = by_seed_ref.get(run.seed)
        if ref is None:
            continue
        ma, mb = (
            folder_metrics(folder_fn(study, run, kind))[name],
            folder_metrics(folder_fn(study, ref, kind))[name],
        )
        ids = common_ids(ma, mb, name, (run.key, ref.key))
        if ids0 is not None and ids != ids0:
            raise ValueError(f"{name}: seeds were evaluated on different samples ({run.key})")
        ids0 = ids
        (a, wa), (b, wb) = ma.aligned(ids), mb.aligned(ids)
        xs.append(a)
        xr.append(b)
        ws.append(np.ones_like(a) if wa is None else wa)
        wr.append(np.ones_like(b) if wb is None else wb)
    if not xs:
        return None
    return np.stack(xs), np.stack(ws), np.stack(xr), np.stack(wr)


def bootstrap_pair(study: StudyConfig, runs, a: str, b: str) -> dict:
    """``{ckpt: {<source>/<metric>: paired difference a - b}}``, seeds pooled (each seed of ``a``
    paired with ``b``'s run of the same seed, a draw keeping all seeds of a sample together)."""
    from geosem.analysis.bootstrap import paired_bootstrap
    runs_a = [r for r in runs if r.variant.name == a]
    runs_b = [r for r in runs if r.variant.name == b]
    bs = study.bootstrap
    out: dict = {}
    for kind in sorted(
        set(study.eval.checkpoints) | set(study.diagnose.checkpoints if study.diagnose.enabled else [])
    ):
        names = []
        if kind in study.eval.checkpoints:
            modes = RANSAC_MODES[study.eval.ransac]
            names += [(eval_dir, f"{mode}/{m}") for mode in modes for m in BOOT_POSE]
        if study.diagnose.enabled and kind in study.diagnose.checkpoints:
            names += [(diagnose_dir, f"diagnose/{m}") for m in BOOT_DIAG]
        res = {}
        for fn, name in names:
            arrays = _stacked(study, runs_a, runs_b, fn, kind, name)
            if arrays is not None:
                xa, wa, xb, wb = arrays
                res[name] = paired_bootstrap(
                    xa, xb, wa, wb, n_resamples=bs.resamples, seed=bs.seed, confidence=bs.confidence
                ).to_dict()
        out[kind] = res
    return out


def bootstrap_vs_reference(study: StudyConfig, runs) -> dict:
    """``{variant: {ckpt: {<source>/<metric>: paired difference}}}``, seeds pooled."""
    return {
        v.name: bootstrap_pair(study, runs, v.name, study.reference)
        for v in study.variants
        if v.name != study.reference
    }


def bootstrap_contrasts(study: StudyConfig, runs) -> dict:
    """``{"a - b": {ckpt: {...}}}`` of the study's ``contrasts`` whose variants both have runs."""
    have = {r.variant.name for r in runs}
    return {
        f"{a} - {b}": bootstrap_pair(study, runs, a, b)
        for a, b in study.contrast_pairs()
        if a in have and b in have
    }


def _pooled_errors(study: StudyConfig, runs, kind: str, mode: str) -> dict:
    from geosem.analysis.compare import folder_metrics
    out: dict = {"loc_m": {}, "ori_deg": {}}
    for v in study.variants:
        mine = [folder_metrics(eval_dir(study, r, kind) / mode) for r in runs if r.variant.name == v.name]
        if not mine:  # a variant without a finished run (a partial report) has no curve
            continue
        for key in out:
            out[key][_label(v)] = np.concatenate([m[f"{mode}/{key}"].values for m in mine])
    return out


def figures(study: StudyConfig, runs, agg: dict, boot: dict, out: Path) -> list[str]:
    from geosem.analysis.figures import bars_figure, cumulative_figure

    written = []
    labels = [agg[v.name]["label"] for v in study.variants]
    others = [v for v in study.variants if v.name != study.reference]
    ref_label = agg[study.reference]["label"]
    for kind in study.eval.checkpoints:
        for mode in RANSAC_MODES[study.eval.ransac]:
            p = cumulative_figure(
                out / f"fig_cumulative_{kind}_{mode}.png", _pooled_errors(study, runs, kind, mode)
            )
            written.append(p.name)
            panels = []
            for key, label in (("loc_mean_m", "loc mean (m)"), ("ori_mean_deg", "ori mean (deg)")):
                st = [agg[v.name]["eval"][kind][mode][key] for v in study.variants]
                mean = [s["mean"] for s in st]
                sd = [0.0 if math.isnan(s["std"]) else s["std"] for s in st]
                panels.append(
                    (
                        f"{label}, mean +- std over seeds",
                        labels,
                        mean,
                        [m - s for m, s in zip(mean, sd)],
                        [m + s for m, s in zip(mean, sd)],
                        False,
                    )
                )
            for metric, label in (("loc_m", "loc error"), ("ori_deg", "ori error")):
                rs = [boot[v.name][kind].get(f"{mode}/{metric}") for v in others]
                if others and all(rs):
                    panels.append(
                        (
                            f"{label}: variant - {ref_label} (95 % CI)",
                            [agg[v.name]["label"] for v in others],
                            [r["diff"] for r in rs],
                            [r["ci_low"] for r in rs],
                            [r["ci_high"] for r in rs],
                            True,
                        )
                    )
            written.append(bars_figure(out / f"fig_bars_{kind}_{mode}.png", panels).name)
    return written


def _cell(s: dict, digits: int = 2) -> str:
    if math.isnan(s["mean"]):
        return "n/a"
    return f"{s['mean']:.{digits}f}" + ("" if math.isnan(s["std"]) else f" ± {s['std']:.{digits}f}")


def _grouped(keys: list[str]) -> str:
    """``["a/seed0", "a/seed1", "b/seed0"]`` -> ``"a/seed0,1, b/seed0"``."""
    seeds: dict[str, list[str]] = {}
    for k in keys:
        v, _, s = k.rpartition("/seed")
        seeds.setdefault(v, []).append(s)
    return ", ".join(f"{v}/seed{','.join(s)}" for v, s in seeds.items())


def headline(study: StudyConfig, agg: dict, boot: dict, kind: str) -> list[str]:
    """One row per variant: the pose figures (mean +- std over seeds) of checkpoint ``kind``
    with RANSAC when evaluated (else without), the diagnostic, and the paired difference of the
    mean localisation / orientation error to the reference with its CI."""
    mode = RANSAC_MODES[study.eval.ransac][-1]  # ransac when evaluated
    dkind = kind if study.diagnose.enabled and kind in study.diagnose.checkpoints else None
    ref = agg[study.reference]["label"]
    lines = [
        f"## Headline: {kind} checkpoint, {mode}; Δ = variant − {ref} (paired bootstrap, seeds pooled)",
        "",
        "| variant | seeds | loc mean (m) | ori mean (°) | R@5m,20° (%) | Corr@3m (%) | Σ_k w "
        "| Δ loc (m) [95 % CI] | Δ ori (°) [95 % CI] |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- |",
    ]

    def diff(name: str, metric: str) -> str:
        r = boot.get(name, {}).get(kind, {}).get(f"{mode}/{metric}")
        if r is None:
            return "—"
        star = " *" if r["excludes_zero"] else ""
        return f"{r['diff']:+.2f} [{r['ci_low']:+.2f}, {r['ci_high']:+.2f}]{star}"

    for v in study.variants:
        a = agg[v.name]
        ev = a["eval"][kind][mode]
        dg = a["diagnose"].get(dkind, {}) if dkind else {}
        na = {"mean": float("nan"), "std": float("nan")}
        lines.append(
            f"| {a['label']} | {len(a['seeds'])} | {_cell(ev['loc_mean_m'])} | {_cell(ev['ori_mean_deg'])} | "
            f"{_cell(ev['recall_5m_20deg'], 1)} | {_cell(dg.get('corr_3m_pct', na), 1)} | "
            f"{_cell(dg.get('mean_col_mass', na), 3)} | {diff(v.name, 'loc_m')} | {diff(v.name, 'ori_deg')} |"
        )
    return lines + ["", "`*`: the interval excludes 0.", ""]


def _boot_rows(name: str, per_kind: dict) -> list[str]:
    """Table rows ``| name | ckpt | metric | a | b | diff | CI | excludes 0 |`` of one pair."""
    return [
        f"| {name} | {kind} | {metric} | {r['a']:.3f} | {r['b']:.3f} | {r['diff']:+.3f} | "
        f"[{r['ci_low']:+.3f}, {r['ci_high']:+.3f}] | {'yes' if r['excludes_zero'] else 'no'} |"
        for kind, res in per_kind.items()
        for metric, r in res.items()
    ]


def markdown(study: StudyConfig, agg: dict, boot: dict, figs: list[str], meta: dict) -> str:
    from geosem.analysis.diagnose import SUMMARY_LABELS
    from geosem.train.metrics import METRIC_LABELS

    lines = [
        f"# Study `{study.name}`",
        "",
        f"- study file: `{study.source}`",
        f"- command: `{meta['command']}`",
        f"- seeds: {study.seeds}; reference: {agg[study.reference]['label']}; "
        f"eval split `{study.eval.split}`, diagnose split `{study.diagnose.split}`",
        f"- runs finished: {meta.get('runs_finished', '?')} of {meta.get('runs_planned', '?')}"
        + (f"; not yet run (not in the tables): {_grouped(meta['runs_missing'])}"
           if meta.get("runs_missing") else ""),
        "",
    ]
    for kind in study.eval.checkpoints:
        lines += headline(study, agg, boot, kind)
    for kind in study.eval.checkpoints:
        for mode in RANSAC_MODES[study.eval.ransac]:
            lines += [
                f"## {kind} checkpoint, {mode} (mean ± std over seeds)",
                "",
                "| variant | " + " | ".join(METRIC_LABELS.get(k, k) for k in POSE_KEYS) + " |",
                "| --- |" + " ---: |" * len(POSE_KEYS),
            ]
            for v in study.variants:
                st = agg[v.name]["eval"][kind][mode]
                lines.append(
                    f"| {agg[v.name]['label']} | " + " | ".join(_cell(st[k]) for k in POSE_KEYS) + " |"
                )
            lines.append("")
    for kind in study.diagnose.checkpoints if study.diagnose.enabled else []:
        lines += [
            f"## Correspondence diagnostic, {kind} checkpoint (mean ± std over seeds)",
            "",
            "| variant | " + " | ".join(SUMMARY_LABELS.get(k, k) for k in DIAG_KEYS) + " |",
            "| --- |" + " ---: |" * len(DIAG_KEYS),
        ]
        for v in study.variants:
            st = agg[v.name]["diagnose"][kind]
            lines.append(
                f"| {agg[v.name]['label']} | " + " | ".join(_cell(st[k], 3) for k in DIAG_KEYS) + " |"
            )
        lines.append("")
    lines += [
        f"## Paired bootstrap: variant − {agg[study.reference]['label']}, seeds pooled "
        f"({study.bootstrap.resamples} resamples, {100 * study.bootstrap.confidence:g} % percentile CI)",
        "",
        "| variant | checkpoint | metric | variant | reference | difference | CI | excludes 0 |",
        "| --- | --- | --- | ---: | ---: | ---: | --- | --- |",
    ]
    for name, per_kind in boot.items():
        lines += _boot_rows(agg[name]["label"], per_kind)
    contrasts = meta.get("contrasts") or {}
    if contrasts:
        lines += [
            "",
            "## Paired bootstrap: further contrasts (A − B), seeds pooled",
            "",
            "| A − B | checkpoint | metric | A | B | difference | CI | excludes 0 |",
            "| --- | --- | --- | ---: | ---: | ---: | --- | --- |",
        ]
        for pair, per_kind in contrasts.items():
            lines += _boot_rows(pair, per_kind)
    lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figs]
    return "\n".join(lines) + "\n"


def write_report(study: StudyConfig, runs, out: Path, command: str = "", planned=None) -> dict:
    """The report over ``runs`` (finished runs). ``planned``: every run of the study; those not in
    ``runs`` are listed as missing, and variants without any finished run (the reference aside)
    are left out of the tables, so a study stopped part-way reports what it has, and says so."""
    import dataclasses

    from geosem.config import git_revision

    planned = list(runs) if planned is None else list(planned)
    done = {r.key for r in runs}
    missing = [r.key for r in planned if r.key not in done]
    have = {r.variant.name for r in runs} | {study.reference}
    study = dataclasses.replace(study, variants=[v for v in study.variants if v.name in have])
    results = [run_results(study, r) for r in runs]
    agg = aggregate(study, results)
    boot = bootstrap_vs_reference(study, runs)
    contrasts = bootstrap_contrasts(study, runs)
    figs = figures(study, runs, agg, boot, out)
    meta = {
        "name": study.name,
        "source": study.source,
        "seeds": study.seeds,
        "reference": study.reference,
        "git_revision": git_revision(),
        "command": command or f"geosem study --config {study.source}",
        "runs_finished": len(runs),
        "runs_planned": len(planned),
        "runs_missing": missing,
    }
    data = {"meta": meta, "variants": agg, "bootstrap": boot, "contrasts": contrasts, "runs": results,
            "figures": figs}
    (out / "study.json").write_text(json.dumps(data, indent=1))
    (out / "study.md").write_text(markdown(study, agg, boot, figs, {**meta, "contrasts": contrasts}))
    return data

"""Per-sample metrics of an evaluation / diagnostic folder, and their paired comparison.

A folder is read as whatever it holds:

- an evaluation folder of ``geosem eval`` (``<mode>/predictions.csv`` for ``ransac`` /
  ``no_ransac``) or one mode folder (``predictions.csv``): per sample ``loc_m``, ``ori_deg`` and
  each recall as a 0 / 100 indicator (its mean is the recall in percent); with ``dataset: kitti``
  in ``metrics.json`` also the lateral / longitudinal / orientation recalls;
- a diagnostic folder of ``geosem diagnose`` (``diagnose.csv``): ``corr_err_m`` and
  ``corr_{1,3,5}m_pct`` weighted by the sample's used cells (the cell-pooled figures of the
  summary), ``valid_cell_ratio``, ``low_mass_col_frac``.

Metrics are named ``<source>/<metric>`` (``ransac/loc_m``, ``diagnose/corr_err_m``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

EVAL_MODES = ("ransac", "no_ransac")


@dataclass
class Metric:
    ids: list[str]  # sample ids, in file order
    values: np.ndarray  # [n]
    weights: np.ndarray | None = None  # [n] or None (plain mean)

    def aligned(self, ids: list[str]) -> tuple[np.ndarray, np.ndarray | None]:
        pos = {s: i for i, s in enumerate(self.ids)}
        idx = np.array([pos[s] for s in ids], dtype=np.int64)
        return self.values[idx], None if self.weights is None else self.weights[idx]


def _unique_ids(ids: list[str], where: Path) -> list[str]:
    if len(set(ids)) != len(ids):
        dup = sorted({s for s in ids if ids.count(s) > 1})[:5]
        raise ValueError(f"{where}: duplicated sample ids ({', '.join(dup)}, ...)")
    return ids


def _is_kitti(mode_dir: Path) -> bool:
    for f in (mode_dir.parent / "metrics.json", mode_dir / "metrics.json"):
        if f.is_file():
            meta = json.loads(f.read_text()).get("meta", {})
            if meta:
                return meta.get("dataset") == "kitti"
    return False


def pose_metrics(pred_csv: Path, kitti: bool = False) -> dict[str, Metric]:
    """Per-sample pose errors and recall indicators of a ``predictions.csv``."""
    from geosem.train.cli_eval import read_predictions
    from geosem.train.metrics import (
        KITTI_DEGREES,
        KITTI_METRES,
        VIGOR_JOINT,
        _tag,
        pose_errors,
        rows_to_arrays,
    )

    rows = read_predictions(pred_csv)
    ids = _unique_ids([r["sample_id"] for r in rows], pred_csv)
    a = rows_to_arrays(rows)
    e = pose_errors(a["gt_xy"], a["gt_yaw"], a["pred_xy"], a["pred_yaw"])
    out = {"loc_m": Metric(ids, e["loc_m"]), "ori_deg": Metric(ids, e["ori_deg"])}
    for m, d in VIGOR_JOINT:
        out[f"recall_{_tag(m)}m_{_tag(d)}deg"] = Metric(ids, 100.0 * ((e["loc_m"] < m) & (e["ori_deg"] < d)))
    if kitti:
        for m in KITTI_METRES:
            out[f"recall_lat_{_tag(m)}m"] = Metric(ids, 100.0 * (e["lat_m"] < m))
            out[f"recall_lon_{_tag(m)}m"] = Metric(ids, 100.0 * (e["lon_m"] < m))
        for d in KITTI_DEGREES:
            out[f"recall_ori_{_tag(d)}deg"] = Metric(ids, 100.0 * (e["ori_deg"] < d))
    return out


def diagnose_metrics(csv_path: Path) -> dict[str, Metric]:
    """Per-sample diagnostic figures; correspondence ones weighted by the used cells."""
    from geosem.analysis.cli_diagnose import read_csv
    from geosem.analysis.diagnose import THRESHOLDS_M, _tag

    rows = read_csv(csv_path)
    ids = _unique_ids([r["sample_id"] for r in rows], csv_path)
    col = {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k != "sample_id"} if rows else {}
    used = col.get("n_used", np.zeros(0))
    out = {"corr_err_m": Metric(ids, col.get("corr_err_mean_m", np.zeros(0)), used),
           "valid_cell_ratio": Metric(ids, col.get("valid_cell_ratio", np.zeros(0)))}
    for r in THRESHOLDS_M:
        out[f"corr_{_tag(r)}m_pct"] = Metric(ids, col.get(f"corr_{_tag(r)}m_pct", np.zeros(0)), used)
    low = col.get("low_mass_col_frac", np.zeros(0))
    if low.size and np.isfinite(low).all():
        out["low_mass_col_frac"] = Metric(ids, low, col["n_cols_valid"])
    return out


def folder_metrics(folder: Path) -> dict[str, Metric]:
    """Every per-sample metric a folder holds, named ``<source>/<metric>``."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder")
    out: dict[str, Metric] = {}
    modes = [m for m in EVAL_MODES if (folder / m / "predictions.csv").is_file()]
    if modes and not (folder / "metrics.json").is_file():  # geosem eval writes it last
        raise FileNotFoundError(f"{folder}: incomplete evaluation folder ({'/'.join(modes)}/predictions.csv "
                                f"but no metrics.json: its evaluation was interrupted); rerun geosem eval")
    if (folder / "predictions.csv").is_file():
        out.update({f"{folder.name}/{k}": v for k, v in
                    pose_metrics(folder / "predictions.csv", _is_kitti(folder)).items()})
    for mode in EVAL_MODES:
        if (folder / mode / "predictions.csv").is_file():
            out.update({f"{mode}/{k}": v for k, v in
                        pose_metrics(folder / mode / "predictions.csv", _is_kitti(folder / mode)).items()})
    if (folder / "diagnose.csv").is_file():
        out.update({f"diagnose/{k}": v for k, v in diagnose_metrics(folder / "diagnose.csv").items()})
    if not out:
        raise FileNotFoundError(f"{folder}: neither an evaluation folder (<mode>/predictions.csv), a mode "
                                "folder (predictions.csv) nor a diagnostic folder (diagnose.csv)")
    return out


def common_ids(a: Metric, b: Metric, name: str, where: tuple[str, str]) -> list[str]:
    """The shared sample ids (sorted), or a ValueError when the sample sets differ."""
    sa, sb = set(a.ids), set(b.ids)
    if sa != sb:
        only_a, only_b = sorted(sa - sb), sorted(sb - sa)
        raise ValueError(
            f"{name}: the runs were evaluated on different samples ({len(sa)} in {where[0]}, {len(sb)} in "
            f"{where[1]}; {len(only_a)} only in the first, e.g. {only_a[:3]}; {len(only_b)} only in the "
            f"second, e.g. {only_b[:3]}); evaluate both on the same split and --max-samples")
    return sorted(sa)


def compare_folders(dir_a: Path, dir_b: Path, n_resamples: int = 2000, seed: int = 0,
                    metrics: list[str] | None = None) -> dict[str, dict]:
    """Paired bootstrap of ``A - B`` for every metric both folders hold (or those named)."""
    from geosem.analysis.bootstrap import paired_bootstrap

    ma, mb = folder_metrics(dir_a), folder_metrics(dir_b)
    names = [k for k in ma if k in mb]
    if metrics:
        unknown = [m for m in metrics if m not in names]
        if unknown:
            raise ValueError(f"unknown metric(s) {', '.join(unknown)}; both folders hold: {', '.join(names)}")
        names = metrics
    if not names:
        raise ValueError(f"{dir_a} and {dir_b} hold no metric in common ({', '.join(ma)} vs {', '.join(mb)})")
    out = {}
    for name in names:
        ids = common_ids(ma[name], mb[name], name, (str(dir_a), str(dir_b)))
        (xa, wa), (xb, wb) = ma[name].aligned(ids), mb[name].aligned(ids)
        out[name] = paired_bootstrap(xa, xb, wa, wb, n_resamples=n_resamples, seed=seed).to_dict()
    return out


def markdown(results: dict[str, dict], label_a: str = "A", label_b: str = "B") -> str:
    lines = [f"| metric | {label_a} | {label_b} | {label_a} - {label_b} | 95 % CI | excludes 0 | samples |",
             "| --- | ---: | ---: | ---: | --- | --- | ---: |"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['a']:.3f} | {r['b']:.3f} | {r['diff']:+.3f} | "
                     f"[{r['ci_low']:+.3f}, {r['ci_high']:+.3f}] | {'yes' if r['excludes_zero'] else 'no'} | "
                     f"{r['n_samples']} |")
    return "\n".join(lines) + "\n"

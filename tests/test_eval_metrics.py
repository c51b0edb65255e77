"""`geosem eval` output against an independent recomputation from predictions.csv."""

import csv
import json
import math

import numpy as np
import pytest
import torch
from _train_toy import make_trainer

from geosem.train.build import build_dataset, eval_loader
from geosem.train.cli_eval import evaluate_checkpoint
from geosem.train.evaluate import predict_split
from geosem.train.fit import fit
from geosem.train.metrics import metrics_from_rows
from geosem.train.toy import ToyModel


def _independent(rows):
    """Plain-python metrics: the definitions of the paper, written again."""
    loc, ori = [], []
    for r in rows:
        loc.append(math.hypot(float(r["pred_east_m"]) - float(r["gt_east_m"]),
                              float(r["pred_north_m"]) - float(r["gt_north_m"])))
        d = abs(float(r["pred_yaw_deg"]) - float(r["gt_yaw_deg"])) % 360.0
        ori.append(min(d, 360.0 - d))
    n = len(rows)
    rec = {f"recall_{m}m_{d}deg": 100.0 * sum(a < m and b < d for a, b in zip(loc, ori)) / n
           for m, d in ((1, 5), (3, 10), (5, 20))}
    return {"n_samples": n, "n_failed": sum(int(r["ok"]) == 0 for r in rows),
            "loc_mean_m": sum(loc) / n, "loc_median_m": float(np.median(loc)),
            "ori_mean_deg": sum(ori) / n, "ori_median_deg": float(np.median(ori)), **rec}


def test_eval_matches_recomputation(tmp_path):
    tr = make_trainer(tmp_path / "run", "train.max_steps=2", "train.val_every=-1", "train.lr=0.01")
    fit(tr)
    ckpt = tr.state.last_checkpoint
    out = tmp_path / "eval"
    res = evaluate_checkpoint(ckpt, "test", ("no_ransac", "ransac"), out)
    saved = json.loads((out / "metrics.json").read_text())
    assert set(saved) == {"no_ransac", "ransac", "meta"} and (out / "metrics.md").is_file()
    with open(out / "ransac" / "predictions.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["sample_id", "gt_east_m", "gt_north_m", "gt_yaw_deg", "pred_east_m",
                             "pred_north_m", "pred_yaw_deg", "ok"]
    assert len(rows) == 30 and len({r["sample_id"] for r in rows}) == 30  # every test sample once
    ref = _independent(rows)
    for k, v in ref.items():
        assert saved["ransac"][k] == pytest.approx(v, abs=1e-9), k
        assert res["ransac"][k] == pytest.approx(v, abs=1e-9), k


def _row(gt_yaw, pred_yaw, gt=(0.0, 0.0), pred=(0.0, 0.0), ok=1):
    return {"sample_id": "x", "gt_east_m": gt[0], "gt_north_m": gt[1], "gt_yaw_deg": gt_yaw,
            "pred_east_m": pred[0], "pred_north_m": pred[1], "pred_yaw_deg": pred_yaw, "ok": ok}


def test_yaw_wraps_and_recalls_are_strict():
    m = metrics_from_rows([_row(359.0, 1.0), _row(-179.0, 179.0), _row(10.0, 15.0)])
    assert m["ori_median_deg"] == pytest.approx(2.0) and m["ori_mean_deg"] == pytest.approx(3.0)
    assert m["recall_1m_5deg"] == pytest.approx(200 / 3)  # 5 deg is not < 5 deg
    m = metrics_from_rows([_row(0.0, 0.0, pred=(1.0, 0.0))])
    assert m["recall_1m_5deg"] == 0.0 and m["recall_3m_10deg"] == 100.0


def test_kitti_lateral_longitudinal_along_gt_heading():
    # heading east (90 deg): an error 2 m east is longitudinal, 0.5 m south is lateral
    m = metrics_from_rows([_row(90.0, 90.5, pred=(2.0, -0.5))], kitti=True)
    assert m["recall_lon_1m"] == 0.0 and m["recall_lon_3m"] == 100.0
    assert m["recall_lat_1m"] == 100.0
    assert m["recall_ori_1deg"] == 100.0 and "recall_ori_5deg" in m


class FailsOdd(ToyModel):
    def predict_pose(self, pred, batch, ransac=False, generator=None):
        pose, ok = super().predict_pose(pred, batch, ransac, generator)
        return pose, ok & (batch["_index"] % 2 == 0)


def test_failed_solves_are_kept_with_fallback(tmp_path):
    from accelerate import Accelerator

    tr = make_trainer(tmp_path, "train.max_steps=1")
    ds = build_dataset(tr.cfg, "test")
    rows = predict_split(FailsOdd(), eval_loader(tr.cfg, ds, 1, 0, 7), Accelerator(cpu=True), True, 0)
    assert len(rows) == len(ds) == 30
    failed = [r for r in rows if r["ok"] == 0]
    assert len(failed) == 15 and all(r["pred_east_m"] == r["pred_north_m"] == r["pred_yaw_deg"] == 0.0
                                     for r in failed)
    assert metrics_from_rows(rows)["n_failed"] == 15
    assert torch.tensor([r["_index"] for r in rows]).tolist() == list(range(30))

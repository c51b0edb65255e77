"""The GT-aligned correspondence diagnostic on analytic descriptors, and its files."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from geosem.analysis.diagnose import batch_rows, summarize


def _cfg(n: int, extent: float):
    return SimpleNamespace(model=SimpleNamespace(grid={"n": n, "extent": extent, "n_z": 3, "z_min": -10.0,
                                                       "z_max": 10.0}, temperature=0.1))


def _targets(xy_grd, yaw_deg, t):
    """GT-aligned (east, north), written out: p_sat = R(yaw) p_grd + t, R = [[c, s], [-s, c]]."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    x, y = xy_grd[..., 0], xy_grd[..., 1]
    return torch.stack([t[0] + c * x + s * y, t[1] - s * x + c * y], -1)


def _case(b: int, n: int, extent: float, tile_px: int, mpp: float, n_sat: int, seed: int = 0,
          yaw_max: float = 180.0, shift_m: float = 6.0):
    """Batch with random GT poses; satellite descriptor = one-hot of its cell; ground descriptor =
    one-hot of the satellite cell containing its GT-aligned position (zero outside the tile)."""
    g = torch.Generator().manual_seed(seed)
    yaw = (torch.rand(b, generator=g) * 2 - 1) * yaw_max
    t = (torch.rand(b, 2, generator=g) * 2 - 1) * shift_m
    idx = torch.arange(n, dtype=torch.float32)
    pitch = 2 * extent / (n - 1)
    xy_grd = torch.stack(torch.meshgrid(idx, idx, indexing="ij"), -1).flip(-1) * pitch - extent
    xy_grd[..., 1] = -xy_grd[..., 1]  # row 0 farthest forward (+y), col 0 farthest left (-x)
    ns = n_sat * n_sat
    size_m, cell_m = tile_px * mpp, tile_px * mpp / n_sat
    desc_grd = torch.zeros(b, ns, n, n)
    for i in range(b):
        tgt = _targets(xy_grd, float(yaw[i]), t[i].tolist())
        col = torch.floor((tgt[..., 0] + size_m / 2) / cell_m).long()
        row = torch.floor((size_m / 2 - tgt[..., 1]) / cell_m).long()
        inside = (col >= 0) & (col < n_sat) & (row >= 0) & (row < n_sat)
        flat = (row * n_sat + col).clamp(0, ns - 1)
        desc_grd[i].permute(1, 2, 0).reshape(-1, ns)[torch.arange(n * n), flat.reshape(-1)] = \
            inside.reshape(-1).float()
    desc_sat = torch.eye(ns).reshape(ns, n_sat, n_sat)[None].expand(b, -1, -1, -1).clone()
    pred = {"desc_grd": desc_grd, "desc_sat": desc_sat, "valid_grd": torch.ones(b, n, n, dtype=torch.bool),
            "valid_sat": torch.ones(b, n_sat, n_sat, dtype=torch.bool), "dustbin": torch.tensor(1.0),
            "weights": torch.full((b, n, n, 3), 0.1)}
    batch = {"sat": torch.zeros(b, 3, tile_px, tile_px), "sat_mpp": torch.full((b,), mpp),
             "gt_xy_m": t, "gt_yaw_deg": yaw, "sample_id": [f"s{i}" for i in range(b)],
             "_index": torch.arange(b)}
    return pred, batch


def _summary(pred, batch, cfg):
    rows, _, _ = batch_rows(pred, batch, cfg)
    return rows, summarize(rows, np.concatenate([r["_err"] for r in rows]))


def test_one_hot_gt_aligned_descriptors_give_corr_1m_100(one_thread):
    # tile 64 m, 48 x 48 satellite cells (pitch 1.33 m: half-diagonal 0.94 m < 1 m)
    pred, batch = _case(b=3, n=9, extent=20.0, tile_px=64, mpp=1.0, n_sat=48)
    rows, s = _summary(pred, batch, _cfg(9, 20.0))
    assert s["corr_1m_pct"] == 100.0 and s["corr_3m_pct"] == 100.0
    assert s["corr_err_mean_m"] <= math.hypot(64 / 48, 64 / 48) / 2 + 1e-5
    assert all(r["n_used"] > 0 for r in rows)


def test_yaw_sign_error_breaks_the_one_hot_case(one_thread):
    pred, batch = _case(b=3, n=9, extent=20.0, tile_px=64, mpp=1.0, n_sat=48, seed=1)
    batch["gt_yaw_deg"] = -batch["gt_yaw_deg"]  # the wrong sign of the convention
    _, s = _summary(pred, batch, _cfg(9, 20.0))
    assert s["corr_1m_pct"] < 50.0


def test_shuffled_descriptors_give_chance(one_thread):
    # a 16 m tile and a 12 m grid: chance@5m is about 30 %, so the comparison is not trivially 0 ~ 0
    pred, batch = _case(b=24, n=9, extent=6.0, tile_px=12, mpp=16 / 12, n_sat=12, seed=2, shift_m=2.0)
    g = torch.Generator().manual_seed(3)
    for i in range(pred["desc_sat"].shape[0]):
        perm = torch.randperm(144, generator=g)
        pred["desc_sat"][i] = pred["desc_sat"][i].reshape(144, 144)[:, perm].reshape(144, 12, 12)
    _, s = _summary(pred, batch, _cfg(9, 6.0))
    assert 15.0 < s["chance_5m_pct"] < 50.0
    for r in ("1", "3", "5"):
        assert abs(s[f"corr_{r}m_pct"] - s[f"chance_{r}m_pct"]) < 5.0, r


def test_valid_cell_ratio_counts_cells_inside_the_tile(one_thread):
    # camera at the centre, yaw 0, tile +-8 m, grid -12, -9, ..., 12 m: 5 x 5 of 9 x 9 cells inside
    pred, batch = _case(b=1, n=9, extent=12.0, tile_px=16, mpp=1.0, n_sat=8, shift_m=0.0, yaw_max=0.0)
    rows, s = _summary(pred, batch, _cfg(9, 12.0))
    assert rows[0]["n_used"] == 25 and s["valid_cell_ratio"] == pytest.approx(25 / 81)
    pred["valid_grd"][0, 4, 4] = False  # an invalid ground cell is not used
    rows, _ = _summary(pred, batch, _cfg(9, 12.0))
    assert rows[0]["n_used"] == 24


def test_column_mass_statistics(one_thread):
    pred, batch = _case(b=1, n=9, extent=12.0, tile_px=16, mpp=1.0, n_sat=8)
    w = torch.full((1, 9, 9, 3), 0.1)  # sum 0.3
    w[0, :3] = 0.01  # 27 columns with sum 0.03 < 0.05
    pred["weights"] = w
    pred["valid_grd"][0, 8] = False  # 9 invalid columns (sum 0.3) are not counted
    _, s = _summary(pred, batch, _cfg(9, 12.0))
    assert s["low_mass_col_frac"] == pytest.approx(27 / 72)
    assert s["mean_col_mass"] == pytest.approx((27 * 0.03 + 45 * 0.3) / 72)


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from geosem.cli import main

    run = tmp_path_factory.mktemp("run")
    assert main(["train", "--config", "tiny", "--run-dir", str(run),
                 "train.max_steps=2", "train.val_every=-1", "train.progress=false"]) == 0
    return run / "checkpoints" / "step_00000002"


def test_cli_summary_recomputes_from_the_csv(tiny_ckpt, tmp_path, capsys):
    import json

    from geosem.analysis.cli_diagnose import read_cells, read_csv
    from geosem.cli import main

    out = tmp_path / "diag"
    assert main(["diagnose", "--checkpoint", str(tiny_ckpt), "--split", "test", "--max-samples", "5",
                 "--viz", "1", "--out", str(out)]) == 0
    assert "Corr@3m" in capsys.readouterr().out
    rows = read_csv(out / "diagnose.csv")
    assert len(rows) == 5 and len({r["sample_id"] for r in rows}) == 5
    saved = json.loads((out / "summary.json").read_text())
    cells = read_cells(out / "cells.npz")
    assert len(cells) == sum(r["n_used"] for r in rows)
    # plain-python recomputation of the pooled figures from the CSV
    n_used = sum(r["n_used"] for r in rows)
    assert saved["corr_err_mean_m"] == pytest.approx(sum(r["corr_err_sum_m"] for r in rows) / n_used)
    assert saved["corr_err_mean_m"] == pytest.approx(float(cells.astype(np.float64).mean()), rel=1e-6)
    assert saved["corr_3m_pct"] == pytest.approx(100 * sum(r["n_within_3m"] for r in rows) / n_used)
    assert saved["valid_cell_ratio"] == pytest.approx(n_used / sum(r["n_cells"] for r in rows))
    for k, v in summarize(rows, cells).items():
        assert saved[k] == pytest.approx(v, nan_ok=True), k
    assert len(list((out / "samples").glob("*.png"))) == 1
    from geosem.analysis.compare import compare_folders

    same = compare_folders(out, out)["diagnose/corr_err_m"]
    assert same["a"] == pytest.approx(saved["corr_err_mean_m"]) and same["ci_low"] == same["ci_high"] == 0.0


def test_both_ransac_modes_from_one_forward_equal_separate_runs(tiny_ckpt):
    from geosem.train import build
    from geosem.train.cli_eval import load_eval_model
    from geosem.train.evaluate import predict_split, predict_split_modes

    cfg, acc, model = load_eval_model(tiny_ckpt)
    ds = torch.utils.data.Subset(build.build_dataset(cfg, "test"), range(6))
    loader = build.eval_loader(cfg, ds, 1, 0, 4)
    both = predict_split_modes(model, loader, acc, (False, True), cfg.eval.seed)
    for ransac in (False, True):
        alone = predict_split(model, loader, acc, ransac, cfg.eval.seed)
        assert alone == both[ransac]
    assert both[False] != both[True]

"""Paired bootstrap on cases with known answers, and `geosem compare` on hand-written folders."""

import json

import numpy as np
import pytest

from geosem.analysis.bootstrap import paired_bootstrap


def test_constant_shift_has_a_point_interval():
    x = np.random.default_rng(0).normal(5.0, 3.0, 300)
    r = paired_bootstrap(x + 0.7, x)
    assert r.diff == pytest.approx(0.7) and r.ci_low == pytest.approx(0.7) and r.ci_high == pytest.approx(0.7)
    assert r.excludes_zero() and r.frac_resamples_above_zero == 1.0


def test_interval_of_a_mean_matches_the_standard_error():
    # 400 samples, half 0, half 1: the mean 0.5 has standard error 0.5 / 20 = 0.025
    x = np.tile([0.0, 1.0], 200)
    r = paired_bootstrap(x, np.zeros_like(x), n_resamples=4000, seed=1)
    assert r.diff == pytest.approx(0.5)
    assert r.ci_low == pytest.approx(0.5 - 1.96 * 0.025, abs=0.006)
    assert r.ci_high == pytest.approx(0.5 + 1.96 * 0.025, abs=0.006)


def test_pairing_removes_the_shared_sample_variance():
    rng = np.random.default_rng(2)
    hard = rng.normal(0.0, 10.0, 500)  # per-sample difficulty shared by both runs
    noise = rng.normal(0.0, 0.5, 500)
    r = paired_bootstrap(hard + 0.2 + noise, hard)
    width = r.ci_high - r.ci_low
    expected = 2 * 1.96 * noise.std() / np.sqrt(500)  # the difference's own spread, not the difficulty's
    assert width == pytest.approx(expected, rel=0.15)
    assert r.excludes_zero()


def test_weighted_figure_is_the_pooled_mean():
    x, w = np.array([1.0, 3.0]), np.array([3.0, 1.0])
    r = paired_bootstrap(x, np.zeros(2), w, None)
    assert r.a == pytest.approx((3 * 1 + 1 * 3) / 4)


def test_seeds_pool_and_resample_samples_together():
    x = np.random.default_rng(3).normal(1.0, 1.0, 200)
    one = paired_bootstrap(x, np.zeros_like(x), seed=4)
    two = paired_bootstrap(np.stack([x, x]), np.zeros((2, 200)), seed=4)  # a repeated seed adds nothing
    assert (two.ci_low, two.ci_high) == pytest.approx((one.ci_low, one.ci_high))
    assert two.n_runs == 2


def test_seeded_and_refuses_few_resamples():
    x = np.random.default_rng(5).normal(0.0, 1.0, 50)
    assert paired_bootstrap(x, -x, seed=7) == paired_bootstrap(x, -x, seed=7)
    with pytest.raises(ValueError, match="at least 2000"):
        paired_bootstrap(x, x, n_resamples=100)
    with pytest.raises(ValueError, match="same samples"):
        paired_bootstrap(x, x[:10])


def _write_eval(folder, ids, loc, yaw_err=0.0):
    from geosem.train.cli_eval import write_predictions

    rows = [{"sample_id": s, "gt_east_m": 0.0, "gt_north_m": 0.0, "gt_yaw_deg": 10.0, "pred_east_m": e,
             "pred_north_m": 0.0, "pred_yaw_deg": 10.0 + yaw_err, "ok": 1} for s, e in zip(ids, loc)]
    write_predictions(folder / "ransac" / "predictions.csv", rows)
    (folder / "metrics.json").write_text(json.dumps({"meta": {"dataset": "vigor"}}))


def test_compare_cli_known_difference(tmp_path, capsys):
    from geosem.cli import main

    ids = [f"City/{i:03d}" for i in range(60)]
    loc = np.random.default_rng(6).uniform(0.0, 8.0, 60)
    _write_eval(tmp_path / "a", ids[::-1], (loc + 1.0)[::-1], yaw_err=4.0)  # row order does not matter
    _write_eval(tmp_path / "b", ids, loc, yaw_err=-4.0)
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "c")]) == 0
    assert "ransac/loc_m" in capsys.readouterr().out
    res = json.loads((tmp_path / "c" / "compare.json").read_text())["metrics"]
    loc_r = res["ransac/loc_m"]
    assert loc_r["diff"] == pytest.approx(1.0, abs=1e-5) and loc_r["ci_low"] == pytest.approx(1.0, abs=1e-5)
    assert res["ransac/ori_deg"]["diff"] == pytest.approx(0.0, abs=1e-4)
    expected = 100.0 * (np.mean(loc + 1 < 3) - np.mean(loc < 3))
    assert res["ransac/recall_3m_10deg"]["diff"] == pytest.approx(expected)


def test_compare_cli_refuses_different_sample_sets(tmp_path, capsys):
    from geosem.cli import main

    _write_eval(tmp_path / "a", ["x", "y", "z"], [1.0, 2.0, 3.0])
    _write_eval(tmp_path / "b", ["x", "y", "w"], [1.0, 2.0, 3.0])
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "different samples" in err and "'z'" in err and "'w'" in err


def test_compare_writes_beside_the_inputs_by_default(tmp_path, capsys):
    from geosem.cli import main

    ids = [f"City/{i:03d}" for i in range(30)]
    for name in ("a", "b"):
        _write_eval(tmp_path / "runs" / name / "eval" / "best_test", ids, np.linspace(0.0, 5.0, 30))
    a, b = (tmp_path / "runs" / n / "eval" / "best_test" for n in ("a", "b"))
    before = {p: sorted(x.name for x in p.iterdir()) for p in (a, b)}
    assert main(["compare", str(a), str(b), "--resamples", "2000"]) == 0
    assert {p: sorted(x.name for x in p.iterdir()) for p in (a, b)} == before  # nothing inside the inputs
    (out,) = [p for p in a.parent.iterdir() if p.name.startswith("compare_")]
    assert out.name == "compare_best_test_vs_b_eval_best_test" and (out / "compare.json").is_file()
    assert str(out / "compare.md") in capsys.readouterr().out

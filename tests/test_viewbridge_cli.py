"""The ViewBridge back end through the CLI (``train``, ``eval --ransac both``, ``diagnose``) and
the evaluation heat-map reading the pose solvers' mass-weighted ``P_pose``."""

from pathlib import Path

import pytest
import torch

from geosem.models.testing import TINY_SIZES, random_batch, random_targets, tiny_config

ROOT = Path(__file__).resolve().parents[1]
VIEWBRIDGE = ["model.backend=viewbridge", "model.viewbridge.variant=viewbridge",
              "model.lifting=viewbridge_cross_attention", "model.height_mode=learned_softmax",
              "model.fg2_blocks=1", "model.fg2_heads=2", "model.fg2_points=2", "loss.geometry=false",
              "loss.semantic=false", "loss.hard_negative=false"]


def test_eval_heat_map_is_the_mass_weighted_pose_distribution(one_thread):
    from geosem.models.build import build_model
    from geosem.pose.predict import match_context
    from geosem.train.evaluate import matching_heat

    torch.manual_seed(0)
    model = build_model(tiny_config("cnn_small", "radial_vertical", **{"model.backend": "viewbridge"}))
    grd_hw, sat_hw = TINY_SIZES["cnn_small"]
    batch = random_targets(random_batch(2, grd_hw, sat_hw), grd_hw, sat_hw)
    with torch.no_grad():
        pred = model(batch)
    mass = torch.ones_like(pred["mass_grd"])
    mass[:, :5] = 0.0  # five rows of ground cells carry no mass: their matches leave the heat map
    pred["mass_grd"] = mass
    ctx = match_context(pred, batch, model.cfg)
    heat = matching_heat(pred, batch, model.cfg)
    n = ctx.n_sat
    assert torch.allclose(heat, (ctx.P * mass.reshape(2, 1, -1)).sum(-1).reshape(2, n, n))
    assert not torch.allclose(heat, ctx.P.sum(-1).reshape(2, n, n))


@pytest.fixture(scope="module")
def viewbridge_ckpt(tmp_path_factory):
    from geosem.cli import main

    run = tmp_path_factory.mktemp("run_vb")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["train", "--config", "tiny", "--run-dir", str(run), "train.max_steps=2",
                     "train.val_every=-1", "train.progress=false", *VIEWBRIDGE]) == 0
    finally:
        torch.set_num_threads(before)
    return run / "checkpoints" / "step_00000002"


def test_diagnose_runs_on_the_viewbridge_back_end(viewbridge_ckpt, tmp_path, capsys, one_thread):
    import json

    from geosem.analysis.cli_diagnose import read_csv
    from geosem.cli import main

    out = tmp_path / "diag"
    assert main(["diagnose", "--checkpoint", str(viewbridge_ckpt), "--split", "test", "--max-samples", "4",
                 "--viz", "1", "--out", str(out)]) == 0
    assert "Corr@3m" in capsys.readouterr().out
    rows = read_csv(out / "diagnose.csv")
    assert len(rows) == 4 and all(r["n_used"] > 0 for r in rows)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["mean_col_mass"] == pytest.approx(1.0, abs=1e-4)  # sum_k v = 1 (the gate: visibility)
    assert len(list((out / "samples").glob("*.png"))) == 1


def test_eval_both_ransac_modes_on_the_viewbridge_back_end(viewbridge_ckpt, tmp_path, one_thread):
    import json

    from geosem.cli import main

    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(viewbridge_ckpt), "--out", str(out), "--ransac", "both",
                 "--viz", "1", "eval.max_samples=4"]) == 0
    assert json.loads((out / "metrics.json").read_text())["meta"]["checkpoint"].endswith("step_00000002")
    for mode in ("no_ransac", "ransac"):
        assert len((out / mode / "predictions.csv").read_text().splitlines()) == 5, mode  # header + 4
    assert len(list((out / "samples").glob("*.png"))) == 1  # the figure with the P_pose heat map

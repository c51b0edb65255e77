"""``geosem demo`` says what it trains and how long it should take before it starts, and decides
on FG^2-dagger from the step-time ratio it measured on this machine (not an assumed one)."""

from __future__ import annotations

import pytest

from geosem.cli import main

TOY = ["--viz", "0", "--config", "tiny", "data.dataset=toy", "model.backend=toy", "train.max_steps=2",
       "train.val_every=2", "train.lr=0.01"]


def test_demo_announces_and_measures_before_training(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--no-dagger", *TOY]) == 0
    err = capsys.readouterr().err
    first = err.index("geosem demo: training GS-FG2")
    assert "s/step measured, about" in err and " of training" in err and "FG2-dagger" not in err
    assert first < err.index("finished at step 2")  # announced before the training ran


@pytest.mark.parametrize("dagger_s, trained", [(0.01, True), (1e6, False)])
def test_the_dagger_decision_uses_the_measured_ratio(dagger_s, trained, tmp_path, capsys, monkeypatch):
    import geosem.train.demo as demo

    def fake(config, overrides, dagger):  # the GS-FG2 step as timed; FG2-dagger at dagger_s
        timing = {"step_s": 0.001, "total_steps": 2, "plan": "batch 2", "device": "cpu"}
        return {"gs_fg2": timing, "fg2_dagger": {**timing, "step_s": dagger_s}}

    monkeypatch.setattr(demo, "measure_step_costs", fake)
    assert main(["demo", "--out", str(tmp_path), "--budget-min", "30", *TOY]) == 0
    err = capsys.readouterr().err
    assert f"x{dagger_s / 0.001:.1f} GS-FG2's" in err
    assert (tmp_path / "fg2_dagger").is_dir() == trained
    assert ("skipping FG2-dagger: at x1000000000.0" in err) == (not trained)


def test_measure_step_costs_times_both_variants_and_leaves_nothing(tmp_path, monkeypatch):
    import tempfile

    from geosem.train.demo import measure_step_costs

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    costs = measure_step_costs("tiny", TOY[4:], dagger=True)
    assert set(costs) == {"gs_fg2", "fg2_dagger"}
    assert all(c["step_s"] > 0 and c["total_steps"] == 2 and c["steps"] == 3 for c in costs.values())
    assert not list(tmp_path.iterdir())  # the timing runs' folders are gone

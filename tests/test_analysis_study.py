"""`geosem study` end to end on the smoke study shortened to 2 steps (2 variants x 2 seeds, reduced RANSAC):
report contents, reuse of finished runs, continuation of an interrupted one, refusal of a
changed definition; the shipped study files load and plan."""

import json
import shutil

import pytest

from geosem.analysis.study import plan_runs
from geosem.analysis.study_config import load_study
from geosem.config import STUDY_DIR, ConfigError

pytestmark = pytest.mark.slow

# the shipped smoke study, shortened: 2 steps (no validation: best = last), 2 diagnosed samples
SMOKE = ["max_steps=2", "diagnose.max_samples=2", "diagnose.viz=0"]


def _no_training(*args, **kwargs):
    raise AssertionError("a finished run was trained again")


def test_smoke_study_end_to_end_resume_and_changed_definition(tmp_path, monkeypatch, capsys):
    from geosem.cli import main

    out = tmp_path / "study"
    args = ["study", "--config", "study_smoke", "--out", str(out), "--no-progress", *SMOKE]
    assert main(args) == 0
    data = json.loads((out / "study.json").read_text())
    assert set(data["variants"]) == {"fg2_dagger", "gs_fg2"} and len(data["runs"]) == 4
    loc = data["variants"]["gs_fg2"]["eval"]["best"]["ransac"]["loc_mean_m"]
    assert loc["n"] == 2 and loc["std"] >= 0.0
    boot = data["bootstrap"]["gs_fg2"]["best"]
    assert {"ransac/loc_m", "no_ransac/ori_deg", "diagnose/corr_err_m"} <= set(boot)
    r = boot["ransac/loc_m"]
    assert r["n_runs"] == 2 and r["ci_low"] <= r["diff"] <= r["ci_high"]
    assert r["diff"] == pytest.approx(r["a"] - r["b"])
    rev = data["contrasts"]["fg2_dagger - gs_fg2"]["best"]["ransac/loc_m"]  # the reverse pair
    assert rev["diff"] == pytest.approx(-r["diff"]) and rev["a"] == pytest.approx(r["b"])
    assert "further contrasts" in (out / "study.md").read_text()
    assert {"fig_cumulative_best_ransac.png", "fig_bars_last_no_ransac.png"} <= set(data["figures"])
    assert all((out / f).is_file() for f in data["figures"])
    assert "GS-FG2" in (out / "study.md").read_text()
    stages = json.loads((out / "runs" / "gs_fg2" / "seed0" / "study_run.json").read_text())["stages"]
    assert stages["eval_best"]["reused"] == "last"  # best == last checkpoint: evaluated once

    # a finished study reuses every run
    monkeypatch.setattr("geosem.train.cli_train.train_main", _no_training)
    assert main(args) == 0
    assert json.loads((out / "study.json").read_text())["variants"] == data["variants"]

    # a key the code added since a run ran does not invalidate it (a changed value does, below)
    run = out / "runs" / "gs_fg2" / "seed1"
    state = json.loads((run / "study_run.json").read_text())
    del state["definition"]["train_config"]["loss"]["vce_points"]
    state["definition_sha"] = "older-code"
    (run / "study_run.json").write_text(json.dumps(state))
    assert main(args) == 0
    added = json.loads((run / "study_run.json").read_text())["keys_added_since_run"]
    assert added == ["train_config.loss.vce_points: '(absent)' -> 10"]

    # an interrupted run continues where it stopped: its evaluation is redone, nothing retrained
    run = out / "runs" / "fg2_dagger" / "seed1"
    state = json.loads((run / "study_run.json").read_text())
    for stage in ("eval_last", "eval_best", "diagnose_best"):
        del state["stages"][stage]
    (run / "study_run.json").write_text(json.dumps(state))
    shutil.rmtree(run / "eval" / "last_test_same")
    assert main(args) == 0
    assert (run / "eval" / "last_test_same" / "metrics.json").is_file()
    assert json.loads((out / "study.json").read_text())["variants"] == data["variants"]
    capsys.readouterr()

    # a changed definition is refused, not reused
    assert main(args[:-3] + ["max_steps=3", *SMOKE[1:]]) == 2
    err = capsys.readouterr().err
    assert "fg2_dagger/seed0" in err and "another definition" in err and "train.max_steps: 2 -> 3" in err


@pytest.mark.parametrize("name", sorted(p.stem for p in STUDY_DIR.glob("study_*.yaml")))
def test_shipped_study_files_plan(name, tmp_path):
    study = load_study(name)
    runs = plan_runs(study, tmp_path)
    assert len(runs) == len(study.variants) * len(study.seeds)
    assert {r.cfg.run.seed for r in runs} == set(study.seeds)
    n = len(study.variants)  # seed-major: each variant's first seed comes before any second seed
    assert [r.seed for r in runs[:n]] == [study.seeds[0]] * n
    assert [r.variant.name for r in runs[:n]] == [v.name for v in study.variants]


def test_a_contrast_must_name_two_variants(tmp_path):
    with pytest.raises(ConfigError, match="contrasts: 'gs_fg2 - nope' is not 'A - B'"):
        load_study("study_smoke", ["contrasts=[gs_fg2 - nope]"])


def test_unknown_study_key_lists_the_valid_ones(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("name: x\nvariants: [{name: a, config: tiny}]\nreference: a\nsedes: [1]\n")
    with pytest.raises(ConfigError, match="unknown key.*sedes.*valid keys: name, variants, seeds"):
        load_study(path)
    path.write_text("name: x\nvariants: [{name: a, config: tiny}]\nreference: b\n")
    with pytest.raises(ConfigError, match="reference 'b' is not a variant"):
        load_study(path)
    path.write_text("name: x\nvariants: [{name: a, config: tiny, overrides: [model.nope=1]}]\nreference: a\n")
    with pytest.raises(ConfigError, match="variant 'a'.*model.nope"):
        plan_runs(load_study(path), tmp_path)
    with pytest.raises(ConfigError, match="unknown key.*max_step\\b"):
        load_study("study_smoke", ["max_step=2"])


def test_only_runs_a_subset_and_the_report_says_what_is_missing(tmp_path, capsys):
    from geosem.cli import main

    out = tmp_path / "study"
    base = ["study", "--config", "study_smoke", "--out", str(out), "--no-progress", *SMOKE, "seeds=[0]"]
    assert main(base + ["--only", "nope"]) == 2
    assert "no variant 'nope'" in capsys.readouterr().err
    assert main(base + ["--only", "gs_fg2"]) == 0
    assert not (out / "runs" / "fg2_dagger").exists()  # the reference was not trained
    data = json.loads((out / "study.json").read_text())
    assert data["meta"]["runs_missing"] == ["fg2_dagger/seed0"] and data["meta"]["runs_finished"] == 1
    assert data["variants"]["gs_fg2"]["eval"]["last"]["ransac"]["loc_mean_m"]["n"] == 1
    assert data["variants"]["fg2_dagger"]["eval"]["last"]["ransac"]["loc_mean_m"]["n"] == 0
    assert "not yet run (not in the tables): fg2_dagger/seed0" in (out / "study.md").read_text()
    # the other variant later (another process could run it at the same time): a complete report
    assert main(base + ["--only", "fg2_dagger"]) == 0
    data = json.loads((out / "study.json").read_text())
    assert data["meta"]["runs_missing"] == [] and data["bootstrap"]["gs_fg2"]["last"]
    report = ["study", "--config", "study_smoke", "--out", str(out), "--report-only", *SMOKE, "seeds=[0]"]
    assert main(report) == 0


def test_another_back_ends_settings_do_not_invalidate_a_run(tmp_path):
    """A run of the fg2 back end keeps its finished stages when a default of model.denseflow /
    model.viewbridge changes; a changed fg2 setting still invalidates it."""
    from geosem.analysis.study import RunState, StudyError, definition, plan_runs

    study = load_study("study_smoke", SMOKE)
    run = plan_runs(study, tmp_path)[0]
    defn = definition(study, run)
    model = defn["train_config"]["model"]
    assert "denseflow" not in model and "viewbridge" not in model
    old = json.loads(json.dumps(defn))
    old["train_config"]["model"]["denseflow"] = {"camera_height_m": 1.65}  # what an older code wrote
    run.dir.mkdir(parents=True)
    (run.dir / "study_run.json").write_text(json.dumps(
        {"definition_sha": "older", "definition": old, "stages": {"train": {"done": True}}}))
    assert RunState(run, defn).done("train")
    old["train_config"]["model"]["descriptor_dim"] = -1
    (run.dir / "study_run.json").write_text(json.dumps({"definition_sha": "older", "definition": old}))
    with pytest.raises(StudyError, match="descriptor_dim"):
        RunState(run, defn)


def test_a_run_another_process_trains_is_skipped_not_fatal(tmp_path, capsys):
    from geosem.cli import main
    from geosem.train.runlock import RunLock

    out = tmp_path / "study"
    lock = RunLock(out / "runs" / "gs_fg2" / "seed0").acquire()  # held as another training would
    try:
        args = ["study", "--config", "study_smoke", "--out", str(out), "--no-progress", *SMOKE, "seeds=[0]"]
        assert main(args) == 0
    finally:
        lock.release()
    assert "skipping gs_fg2/seed0" in capsys.readouterr().err
    data = json.loads((out / "study.json").read_text())
    assert data["meta"]["runs_missing"] == ["gs_fg2/seed0"] and data["meta"]["runs_finished"] == 1

"""``geosem replay``: a tiny run replayed on this machine is identical; a flipped seed or precision
is reported as a difference, named; ``--from`` replays from a recorded checkpoint to the next."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from geosem.cli import main

ROOT = Path(__file__).resolve().parents[1]
SYNTH = Path("data_cache") / "synth_tiny" / "VIGOR"  # under the working directory tests/conftest.py gives

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run(tmp_path_factory, one_thread):
    """4 steps of the tiny GS-FG^2, checkpoints at 2 and 4, a validation at 2 (as recorded runs have)."""
    run_dir = tmp_path_factory.mktemp("replay") / "run"
    assert (
        main(
            [
                "train",
                "--config",
                "tiny",
                "--run-dir",
                str(run_dir),
                f"data.root={SYNTH}",
                "train.max_steps=4",
                "train.ckpt_every=2",
                "train.val_every=2",
                "train.log_every=1",
                "train.image_every=0",
                "run.deterministic=true",
                "run.threads=1",
            ]
        )
        == 0
    )
    return run_dir


def _replay(run: Path, tmp_path: Path, *args: str) -> tuple[int, dict, str]:
    js = tmp_path / "replay.json"
    code = main(["replay", str(run), "--json", str(js), *args])
    return code, json.loads(js.read_text()) if js.is_file() else {}, ""


def test_replay_is_identical_here(run, tmp_path, capsys):
    code, rep, _ = _replay(run, tmp_path, "--steps", "2")
    out = capsys.readouterr().out
    assert code == 0 and rep["verdict"] == "identical", out
    assert rep["weights"]["identical"] and rep["loss"]["identical"] and rep["loss"]["steps"] == 2
    assert rep["rng"]["compared"] and rep["rng"]["identical"]
    assert rep["fingerprint"]["equal"] is True  # env.json of the run vs this machine at run.threads=1
    assert "verdict: IDENTICAL" in out and "replayed under: the recorded config" in out


def test_replay_from_a_checkpoint_to_the_next(run, tmp_path):
    code, rep, _ = _replay(run, tmp_path, "--from", "2")
    assert (rep["start"], rep["end"]) == (2, 4)
    assert code == 0 and rep["verdict"] == "identical"


def test_a_flipped_seed_is_reported_with_the_tensors_and_the_first_step(run, tmp_path, capsys):
    code, rep, _ = _replay(run, tmp_path, "--steps", "2", "run.seed=1")
    out = capsys.readouterr().out
    assert code == 3 and rep["verdict"] == "different"
    assert rep["changed"] == ["run.seed: 0 -> 1"] and "replayed under: run.seed: 0 -> 1" in out
    assert rep["weights"]["beyond"] and rep["weights"]["beyond"][0]["tensor"] in out
    assert rep["loss"]["first_difference"]["step"] == 1  # another init and data order: from the first step
    assert "loss curve: first differs at step 1" in out


def test_a_flipped_precision_is_reported(run, tmp_path, capsys):
    code, rep, _ = _replay(run, tmp_path, "--steps", "2", "train.mixed_precision=no")
    out = capsys.readouterr().out
    assert rep["changed"] == ["train.mixed_precision: bf16 -> no"]
    assert code in (1, 3) and rep["verdict"] in ("within tolerance", "different")
    assert not rep["weights"]["identical"] and rep["loss"]["first_difference"]["step"] == 1
    assert "replayed under: train.mixed_precision: bf16 -> no" in out
    assert f"verdict: {rep['verdict'].upper()}" in out


def test_unknown_steps_and_bad_overrides_are_errors(run, tmp_path, capsys):
    assert main(["replay", str(run), "--steps", "3"]) == 2
    assert "recorded: [2, 4]" in capsys.readouterr().err
    assert main(["replay", str(run), "replay.processes=zero"]) == 2
    assert "replay.processes='zero'" in capsys.readouterr().err
    assert main(["replay", str(tmp_path)]) == 2
    assert "no config.yaml" in capsys.readouterr().err

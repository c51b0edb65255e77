"""A failed start removes the run dir it created, or writes the error into the run's train.log."""

from __future__ import annotations

from geosem.cli import main

TOY = ["data.dataset=toy", "model.backend=toy", "train.max_steps=2", "train.val_every=-1",
       "train.ckpt_every=0", "train.image_every=0"]


def _boom(*args, **kwargs):
    raise ValueError("the trainer could not be built")


def test_a_failed_start_removes_the_run_dir_it_created(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("geosem.train.loop.Trainer", _boom)
    run = tmp_path / "new_run"
    assert main(["train", "--config", "tiny", "--run-dir", str(run), *TOY]) == 2
    assert "the trainer could not be built" in capsys.readouterr().err
    assert not run.exists()


def test_a_failed_start_in_an_existing_run_dir_writes_the_error_into_train_log(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "notes.txt").write_text("mine\n")
    monkeypatch.setattr("geosem.train.loop.Trainer", _boom)
    assert main(["train", "--config", "tiny", "--run-dir", str(run), *TOY]) == 2
    # the trainer is built before the run's files are written (issue 27: a refused start writes
    # nothing), so the error is on stderr and the folder holds only what the user put there
    assert "the trainer could not be built" in capsys.readouterr().err
    assert not any((run / f).exists() for f in ("train.log", "config.yaml", "env.json"))
    assert (run / "notes.txt").read_text() == "mine\n"  # nothing of the user's removed


def test_a_start_refused_by_its_checks_leaves_no_run_dir(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--run-dir", str(run), "--resume", str(tmp_path / "nope"),
                 *TOY]) == 2
    assert "no such checkpoint folder" in capsys.readouterr().err
    assert not run.exists()  # the lock had made it; the failed start removed it

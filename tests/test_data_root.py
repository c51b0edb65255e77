"""A ``data.root`` that does not exist is an error naming the key, before anything is written;
synthetic data is generated on first use only under the default cache (``./data_cache/``)."""

from __future__ import annotations

import pytest

from geosem.cli import main
from geosem.config import load_config
from geosem.train import cli_train

FAST = ["train.max_steps=1", "train.val_every=-1", "train.ckpt_every=0", "train.image_every=0"]


@pytest.mark.parametrize("preset", ["tiny", ""])
def test_a_missing_data_root_fails_before_writing_anything(preset, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    root = tmp_path / "nonexistent" / "VIGOR"
    code = main(["train", "--config", "tiny", "--run-dir", str(tmp_path / "run"), f"data.root={root}",
                 f"data.synth_preset='{preset}'", *FAST])
    err = capsys.readouterr().err
    assert code == 2
    assert f"data.root={root}: no such folder" in err
    assert ("geosem synth --preset tiny --out" in err) == bool(preset)
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no run dir, no generated set, no cache


def test_the_default_cache_is_generated_on_first_use(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    calls = []
    monkeypatch.setattr("geosem.data.synth.generate", lambda preset, out, seed: calls.append((preset, out)))
    cli_train.ensure_synthetic(load_config("tiny"))  # data.root: data_cache/synth_tiny/VIGOR
    assert calls == [("tiny", cli_train.Path("data_cache/synth_tiny"))]


def test_only_under_the_default_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli_train.under_default_cache("data_cache/synth_tiny/VIGOR")
    assert cli_train.under_default_cache(tmp_path / "data_cache" / "x")
    assert not cli_train.under_default_cache("data_cache")  # the cache itself is no data set's root
    assert not cli_train.under_default_cache("data_cache_old/synth_tiny/VIGOR")
    assert not cli_train.under_default_cache("data_cache/../elsewhere/VIGOR")
    assert not cli_train.under_default_cache("/nonexistent/VIGOR")

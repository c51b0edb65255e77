"""The generated synthetic world is seeded by ``data.synth_seed``, never by ``run.seed``."""

from __future__ import annotations

import json

import pytest

from geosem.config import load_config
from geosem.train import cli_train


def _cfg(root, *extra):
    return load_config("tiny", [f"data.root={root}", "data.synth_preset=tiny", *extra])


def test_the_world_seed_does_not_follow_the_run_seed(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr("geosem.data.synth.generate", lambda preset, out, seed: calls.append((preset, seed)))
    monkeypatch.chdir(tmp_path)  # generated on first use only under ./data_cache/
    cli_train.ensure_synthetic(_cfg(tmp_path / "data_cache" / "synth" / "VIGOR", "run.seed=7"))
    assert calls == [("tiny", 0)]


def test_a_set_generated_with_another_seed_is_refused(tmp_path):
    root = tmp_path / "synth" / "VIGOR"
    root.mkdir(parents=True)
    (root.parent / "synth_info.json").write_text(json.dumps({"preset": "tiny", "seed": 3}))
    with pytest.raises(ValueError, match="generated with seed 3.*data.synth_seed=0"):
        cli_train.ensure_synthetic(_cfg(root))
    cli_train.ensure_synthetic(_cfg(root, "data.synth_seed=3"))  # the matching seed is accepted

"""Typed config: YAML over defaults, overrides, clear errors, run records."""

import pytest

from geosem.config import ConfigError, config_diff, load_config, save_resolved


def test_defaults_and_overrides():
    cfg = load_config(None, ["train.lr=0.001", "model.grid.n=21"])
    assert cfg.train.lr == 0.001 and cfg.model.grid.n == 21
    assert cfg.train.global_batch == 24 and cfg.loss.beta == 100.0


def test_yaml_base_chain(tmp_path):
    (tmp_path / "base.yaml").write_text("train:\n  lr: 0.01\nrun:\n  seed: 3\n")
    (tmp_path / "child.yaml").write_text("base: base.yaml\ntrain:\n  epochs: 2\n")
    cfg = load_config(tmp_path / "child.yaml", ["run.seed=5"])
    assert (cfg.train.lr, cfg.train.epochs, cfg.run.seed) == (0.01, 2, 5)


def test_unknown_yaml_key_names_file_and_valid_keys(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("train:\n  learning_rate: 0.1\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "bad.yaml" in msg and "learning_rate" in msg and "lr" in msg and "global_batch" in msg


def test_unknown_override_and_bad_type():
    with pytest.raises(ConfigError, match="valid keys here: .*lr"):
        load_config(None, ["train.lrr=1"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(None, ["train.lr"])
    with pytest.raises(ConfigError, match="train.global_batch"):
        load_config(None, ["train.global_batch=many"])


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("train: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml"):
        load_config(p)


def test_save_resolved_and_diff(tmp_path):
    a = load_config(None, [])
    b = load_config(None, ["train.lr=0.5"])
    path = save_resolved(a, tmp_path / "run")
    assert path.read_text().count("lr:") == 1
    assert (tmp_path / "run" / "git_revision.txt").read_text().strip()
    assert load_config(path).train.lr == a.train.lr
    assert config_diff(a, b) == ["train.lr: 0.0001 -> 0.5"]


def test_choice_tables_of_the_config_match_the_implementations():
    """The typed config owns the names of the static tables (it imports no model / loss code)."""
    from geosem.losses.config import LossConfig
    from geosem.losses.geometry import DEPTH_TARGETS
    from geosem.models.batchnorm import PROJ_NORMS
    from geosem.models.config import DenseFlowConfig, ModelConfig

    assert tuple(DEPTH_TARGETS) == LossConfig.CHOICES["depth_target"]
    assert tuple(PROJ_NORMS) == ModelConfig.CHOICES["proj_norm"] == DenseFlowConfig.CHOICES["norm"]


def test_model_names_are_checked_at_load_time_once_the_builder_is_imported():
    import geosem.models.build  # noqa: F401  (what the CLI imports)

    with pytest.raises(ConfigError, match="model.lifting='nope'.*known: .*fg2_cross_attention"):
        load_config("tiny", ["model.lifting=nope"])
    with pytest.raises(ConfigError, match="model.backend='nope'.*known: denseflow, fg2, viewbridge, toy"):
        load_config("tiny", ["model.backend=nope"])

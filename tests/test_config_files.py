"""Configs live in the top-level configs/ (study files in configs/studies/), ship with the package and
are found by name, by path or by the ``configs/<name>.yaml`` spelling from any directory."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from geosem.config import (
    CONFIG_DIR,
    STUDY_DIR,
    ConfigError,
    config_names,
    load_config,
    resolve_config_path,
    study_names,
)

ROOT = Path(__file__).resolve().parents[1]


def test_config_found_by_name():
    assert resolve_config_path("vigor_cross_unknown_gs_fg2") == CONFIG_DIR / "vigor_cross_unknown_gs_fg2.yaml"


def test_the_checkout_configs_are_the_shipped_ones():
    assert CONFIG_DIR == ROOT / "configs" and STUDY_DIR == ROOT / "configs" / "studies"


@pytest.mark.parametrize("spec", ["configs/tiny.yaml", "geosem/configs/tiny.yaml", "tiny.yaml"])
def test_configs_spelling_maps_to_the_shipped_file_from_anywhere(spec, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config_path(spec) == CONFIG_DIR / "tiny.yaml"


@pytest.mark.parametrize("spec", ["study_smoke", "configs/studies/study_smoke.yaml",
                                  "configs/study_smoke.yaml"])
def test_study_files_found_by_name_and_folder(spec, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_config_path(spec) == STUDY_DIR / "study_smoke.yaml"


def test_an_existing_file_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "tiny.yaml").write_text("run: {name: mine}\n")
    assert load_config("tiny.yaml").run.name == "mine"


def test_unknown_config_lists_the_shipped_training_configs_only():
    with pytest.raises(ConfigError, match="Shipped training configs .*tiny") as e:
        resolve_config_path("no_such_config")
    assert "study_smoke" not in str(e.value) and "_base" not in str(e.value)
    assert "did you mean" not in str(e.value).lower()


def test_unknown_config_says_did_you_mean():
    with pytest.raises(ConfigError, match="Did you mean tiny\\?"):
        load_config("tinyy")
    with pytest.raises(ConfigError, match="study_smoke is a study file: geosem study --config study_smoke"):
        load_config("study_smok")
    with pytest.raises(ConfigError, match="Did you mean study_smoke.*Shipped study files .*ablation") as e:
        resolve_config_path("study_smok", kind="study")
    assert "tiny" not in str(e.value)


def test_a_study_file_given_to_train_is_named_as_such(tmp_path):
    with pytest.raises(ConfigError, match="is a study file .*geosem study --config study_smoke"):
        load_config("study_smoke")
    mine = tmp_path / "my_study.yaml"
    mine.write_text("name: x\nvariants: [{name: a, config: tiny}]\n")
    with pytest.raises(ConfigError, match="my_study.yaml is a study file"):
        load_config(mine)


def test_a_training_config_given_to_study_is_named_as_such():
    from geosem.analysis.study_config import load_study

    with pytest.raises(ConfigError, match="tiny.yaml is a training config, not a study file"):
        load_study("tiny")


def test_configs_live_at_the_top_level_only():
    """One copy in git: configs/ (training configs), configs/studies/ (study files); none in the package."""
    assert not (ROOT / "geosem" / "configs").exists(), "configs live in the top-level configs/ only"
    assert {"tiny", "demo", "vigor_cross_unknown_gs_fg2"} <= set(config_names())
    assert not [n for n in config_names() if n.startswith("study_")], "study files go to configs/studies/"
    assert {"study_smoke", "study_ablation"} <= set(study_names())


def test_pyproject_lists_every_package_and_maps_the_configs():
    """packages is a list (a mapped folder cannot be found): it must name every package folder."""
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {".".join(p.parent.relative_to(ROOT).parts) for top in ("geosem", "devices")
               for p in (ROOT / top).rglob("__init__.py")}
    assert set(tool["packages"]) == folders | {"geosem.configs", "geosem.configs.studies"}
    assert tool["package-dir"] == {"geosem.configs": "configs", "geosem.configs.studies": "configs/studies"}


@pytest.mark.slow
def test_non_editable_install_trains_tiny_from_another_directory(tmp_path):
    """``pip install .`` (into a target folder, no editable link) runs ``train --config tiny`` elsewhere."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("geosem", "devices", "configs"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    target = tmp_path / "site"
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
           "--no-index", "--target", str(target), str(src)]
    subprocess.run(pip, check=True, capture_output=True, text=True, cwd=tmp_path)
    assert (target / "geosem" / "configs" / "tiny.yaml").is_file()
    assert (target / "geosem" / "configs" / "studies" / "study_smoke.yaml").is_file()
    assert not (target / "configs").exists()  # mapped into the package, not a top-level folder
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(target), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "geosem", "train", "--config", "tiny", "--run-dir", "run",
           "train.max_steps=2", "train.val_every=-1", "train.image_every=0", "train.ckpt_every=0"]
    res = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert (work / "run" / "checkpoints").is_dir()
    assert (work / "data_cache" / "synth_tiny").is_dir()  # relative data roots are under the cwd
    code = ("import geosem; from geosem.config import resolve_config_path as r; "
            "from geosem.train.demo import DEFAULT_CONFIG; "
            "from geosem.train.cli_bench import case_overrides; "
            "print(geosem.__file__, r(DEFAULT_CONFIG), r(case_overrides('paper')[0]), r('study_smoke'))")
    probe = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True,
                           check=True)
    paths = probe.stdout.split()  # the package, the demo's, the bench's and a study file: all in the install
    assert len(paths) == 4 and all(p.startswith(str(target)) for p in paths), paths


def test_split_label_is_the_split_as_evaluated():
    from geosem.data.build import split_label

    assert split_label(load_config("tiny").data, "test") == "test_same"
    assert split_label(load_config("tiny", ["data.area=cross"]).data, "test") == "test_cross"
    assert split_label(load_config("tiny", ["data.dataset=kitti"]).data, "test") == "test1"
    assert split_label(load_config("tiny", ["data.dataset=kitti", "data.area=cross"]).data, "test") == "test2"
    assert split_label(load_config("tiny").data, "val") == "val"

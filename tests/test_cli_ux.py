"""Command-line and log behaviour: one override syntax, load-time enum checks, --print-config,
--version, subcommand usage, train.log step lines, env.json, progress bars only on a TTY."""

from __future__ import annotations

import argparse
import io
import json
import re

import pytest

from geosem.cli import main
from geosem.config import ConfigError, load_config

TOY = ["data.dataset=toy", "model.backend=toy", "train.val_every=-1", "train.ckpt_every=0",
       "train.val_images=0"]


@pytest.mark.parametrize("item, valid", [
    ("data.orientation=unkown", "unknown, known"),
    ("train.mixed_precision=fp16", "bf16, no"),
    ("model.height_mode=radiall", "learned_softmax"),
    ("model.proj_norm=global", "global_batch, per_process"),
])
def test_enumerated_keys_are_checked_at_load_time(item, valid):
    with pytest.raises(ConfigError, match=f"{item.split('=')[0]}=.*known: .*{valid}"):
        load_config("tiny", [item])


def test_unknown_device_is_rejected_at_load_time():
    with pytest.raises(ConfigError, match="run.device: unknown device 'tpu'"):
        load_config("tiny", ["run.device=tpu"])


def test_print_config_prints_the_resolved_config_and_trains_nothing(tmp_path, capsys):
    assert main(["train", "--config", "tiny", "--run-dir", str(tmp_path / "r"), "--print-config",
                 "train.lr=0.25"]) == 0
    out = capsys.readouterr().out
    assert "lr: 0.25" in out and "dataset: vigor" in out
    assert not (tmp_path / "r").exists()


def test_version(capsys):
    from geosem import __version__

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"geosem {__version__}"


def test_subcommand_errors_print_the_subcommand_usage(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--config", "tiny", "--no-such-flag"])
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.startswith("usage: geosem train") and "unrecognized arguments: --no-such-flag" in err


def _check_args(*argv: str):
    from geosem.data.check import add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_check_data_reads_a_config_with_full_key_overrides():
    from geosem.data.check import data_config

    args = _check_args("--config", "tiny", "data.root=/elsewhere/VIGOR", "data.positives_only=false")
    cfg = data_config(args)
    assert cfg.grd_size == [32, 64] and cfg.root == "/elsewhere/VIGOR" and cfg.positives_only is False
    with pytest.raises(ConfigError, match="unknown key 'grd_size'"):
        data_config(_check_args("--dataset", "vigor", "--root", "/x", "grd_size=[8,16]"))


def test_train_log_has_a_line_per_log_every_and_the_run_dir_records_the_environment(tmp_path):
    from geosem import __version__

    assert main(["train", "--config", "tiny", "--run-dir", str(tmp_path), *TOY, "train.max_steps=4",
                 "train.log_every=2"]) == 0
    lines = [ln for ln in (tmp_path / "train.log").read_text().splitlines() if re.search(r"INFO step \d", ln)]
    assert [re.search(r"step (\d+)/4", ln).group(1) for ln in lines] == ["2", "4"]
    for ln in lines:
        assert re.search(r"loss pos=\S+ total=\S+ yaw=\S+ lr=\S+ (grad_norm=\S+ )?samples/s=\S+", ln), ln
    env = json.loads((tmp_path / "env.json").read_text())
    assert env["geosem_version"] == __version__ and env["packages"]["torch"] and env["resolved"]["device"]


def test_no_progress_bar_when_stderr_is_not_a_tty(tmp_path, capsys):
    assert main(["train", "--config", "tiny", "--run-dir", str(tmp_path), *TOY, "train.max_steps=2",
                 "train.progress=true"]) == 0
    err = capsys.readouterr().err
    assert "INFO" in err and "\r" not in err and "step/s" not in err and "it/s" not in err


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_log_lines_do_not_interleave_with_the_bar(tmp_path, monkeypatch):
    fake = _Tty()
    monkeypatch.setattr("sys.stderr", fake)
    assert main(["train", "--config", "tiny", "--run-dir", str(tmp_path), *TOY, "train.max_steps=4",
                 "train.log_every=1", "train.progress=true"]) == 0
    text = fake.getvalue()
    assert "\r" in text  # the bar was drawn
    logged = [seg for seg in re.split(r"[\r\n]", text) if " INFO " in seg]
    assert len(logged) >= 4
    for seg in logged:  # each log line starts its own line: no bar text before it
        assert re.match(r"(\d{4}-\d\d-\d\d )?\d\d:\d\d:\d\d (\[\d+/\S+\] )?INFO ", seg), repr(seg)


def test_yaml_no_is_the_no_choice_not_false():
    assert load_config("tiny", ["train.mixed_precision=no"]).train.mixed_precision == "no"

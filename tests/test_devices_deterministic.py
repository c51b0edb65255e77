"""Deterministic mode from one place (devices.set_deterministic), reported by `geosem env`."""

import pytest


@pytest.fixture
def restore_determinism(monkeypatch):
    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    monkeypatch.delenv("HCCL_DETERMINISTIC", raising=False)
    from devices import set_deterministic

    set_deterministic(False)  # whatever an earlier in-process training left on
    yield
    from devices import set_deterministic

    set_deterministic(False)


def test_env_reports_what_deterministic_mode_sets(restore_determinism, capsys):
    from geosem.cli import main

    assert main(["env", "--device", "cpu"]) == 0
    assert "use_deterministic_algorithms False" in capsys.readouterr().out
    assert main(["env", "--device", "cpu", "--deterministic"]) == 0
    out = capsys.readouterr().out
    assert "deterministic mode (run.deterministic=true, applied)" in out
    assert "use_deterministic_algorithms True" in out and "HCCL_DETERMINISTIC true" in out
    assert "CUBLAS_WORKSPACE_CONFIG :4096:8" in out

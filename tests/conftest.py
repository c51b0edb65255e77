"""Shared test fixtures, and the rule that tests write only under pytest's temporary paths.

- Every test runs in a fresh working directory under pytest's temporary folder, whose
  ``data_cache/`` is one folder shared by the session: the shipped configs' relative
  ``data.root: data_cache/synth_<preset>/VIGOR`` is generated there once per session (on first
  use), never into the repository. Module- and session-scoped fixtures run in a session working
  directory with the same ``data_cache/``.
- ``TMPDIR`` (and :mod:`tempfile`) point into pytest's temporary folder, for this process and
  the subprocesses the tests start, so nothing lands in the system's ``/tmp``; pytest keeps a
  session's folder only while a test in it failed (``tmp_path_retention_policy`` in
  pyproject.toml).
- At the end of the session any new or changed file in the repository (outside ``.git``,
  ``.venv``, caches) fails the run, with the paths listed.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_SKIP = {".git", ".venv", ".pytest_cache", ".ruff_cache", "__pycache__", "geosem.egg-info", "build"}


def _repo_files() -> dict[str, float]:
    out = {}
    for folder, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in _SKIP and not d.endswith(".egg-info")]
        for name in files:
            path = os.path.join(folder, name)
            try:
                out[os.path.relpath(path, ROOT)] = os.stat(path).st_mtime
            except OSError:
                pass
    return out


def pytest_sessionstart(session):
    session.config._geosem_repo_before = _repo_files()


def pytest_sessionfinish(session, exitstatus):
    before = getattr(session.config, "_geosem_repo_before", None)
    if before is None:
        return
    after = _repo_files()
    written = sorted(p for p, t in after.items() if before.get(p) != t)
    if written:
        more = f"\n  ... and {len(written) - 20} more" if len(written) > 20 else ""
        shown = "\n  ".join(written[:20]) + more
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        message = (f"tests wrote {len(written)} file(s) into the repository (tests write only under "
                   f"pytest's tmp paths; tests/conftest.py; or they were edited while the tests ran):"
                   f"\n  {shown}")
        if reporter is not None:
            reporter.write_line(message, red=True)
        if session.exitstatus == 0:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session", autouse=True)
def _session_workdir(tmp_path_factory):
    """The session's working directory, its shared ``data_cache/`` and ``TMPDIR``."""
    base = tmp_path_factory.getbasetemp()
    cache, tmp, cwd = base / "data_cache", base / "tmp", base / "cwd"
    for d in (cache, tmp, cwd):
        d.mkdir(exist_ok=True)
    (cwd / "data_cache").symlink_to(cache, target_is_directory=True)
    old_cwd, old_env, old_tempdir = os.getcwd(), os.environ.get("TMPDIR"), tempfile.tempdir
    os.environ["TMPDIR"], tempfile.tempdir = str(tmp), str(tmp)
    os.chdir(cwd)
    yield cache
    os.chdir(old_cwd)
    tempfile.tempdir = old_tempdir
    if old_env is None:
        os.environ.pop("TMPDIR", None)
    else:
        os.environ["TMPDIR"] = old_env


@pytest.fixture(autouse=True)
def _test_workdir(_session_workdir, tmp_path_factory, monkeypatch):
    """Each test in its own working directory (relative ``runs/`` never collide), sharing the
    session's ``data_cache/``; not ``tmp_path`` itself, which the test owns."""
    cwd = tmp_path_factory.mktemp("cwd")
    (cwd / "data_cache").symlink_to(_session_workdir, target_is_directory=True)
    monkeypatch.chdir(cwd)


@pytest.fixture(scope="module")
def one_thread():
    """Tiny tensors on a 2-core machine: one intra-op thread avoids oversubscription."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)

"""Helpers of the fault tests: run ``geosem`` in a subprocess with a fault patched in, time its exit."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SYNTH = Path("data_cache") / "synth_tiny"  # relative to the working directory
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
TOY = ["data.dataset=toy", "model.backend=toy", "train.progress=false", "run.device=cpu",
       "train.val_images=0"]


def script(patch: str, argv: list[str]) -> list[str]:
    """``python -c``: run ``patch`` (Python source), then ``geosem <argv>`` as the process's own
    command (``main()`` without argv: the exit watchdog is armed)."""
    code = (f"import sys\n{patch}\nfrom geosem.cli import main\n"
            f"sys.argv = ['geosem'] + {list(argv)!r}\nsys.exit(main())\n")
    return [sys.executable, "-c", code]


class Timed:
    """A subprocess whose output lines are stamped on arrival: how long it lived after a marker."""

    def __init__(self, cmd: list[str], env: dict | None = None, cwd: Path = ROOT):
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env or ENV, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, errors="replace",
                                     start_new_session=True)  # its own group: a hang is killed whole
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line))

    def wait(self, timeout: float) -> int | None:
        """The exit status, or None after killing a process still alive at ``timeout`` (a hang)."""
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)  # with its children (loader workers, ranks)
            self.proc.wait()
            code = None
        self.t_exit = time.monotonic()
        self.reader.join(5)
        return code

    @property
    def text(self) -> str:
        return "".join(line for _, line in self.lines)

    def seconds_after(self, marker: str) -> float:
        """Seconds from the first line containing ``marker`` to the exit (inf without that line)."""
        for t, line in self.lines:
            if marker in line:
                return self.t_exit - t
        return float("inf")


def copy_tiny_vigor(dest: Path) -> Path:
    """A private copy of the tiny synthetic VIGOR set (its synth_info.json too); returns its root.

    The shared set is generated once under the working directory's ``data_cache/`` (under the
    suite: the session's shared cache, tests/conftest.py), never into the repository."""
    synth = Path.cwd() / SYNTH
    if not (synth / "synth_info.json").is_file():
        subprocess.run([sys.executable, "-m", "geosem", "synth", "--preset", "tiny", "--out", str(synth)],
                       cwd=ROOT, env=ENV, check=True, capture_output=True)
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copytree(synth / "VIGOR", dest / "VIGOR", ignore=shutil.ignore_patterns("resized"))
    shutil.copy2(synth / "synth_info.json", dest / "synth_info.json")
    return dest / "VIGOR"

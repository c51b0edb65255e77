"""One writer per run directory: ``<run>/.lock``, an exclusive POSIX lock plus the holder's name.

The main process of ``geosem train`` takes the lock before it writes anything into the run dir
and keeps it until it exits. The kernel drops a POSIX record lock (``fcntl.lockf``) when its
process dies (SIGKILL, OOM kill), so a crashed run never blocks its own ``--resume auto``; unlike
``flock`` it is not inherited by forked children, so a DataLoader worker that outlives its killed
parent for a moment does not hold the run dir (a test caught exactly that). The holder's
``pid``, host and start time, written into the file, make the refusal of a second writer name
who holds it, and, when found in a lock nobody holds any more, report the stale lock that was
taken over. The file is emptied on a clean release and never removed (removing it would let two
processes lock two different inodes).
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path

LOCK_NAME = ".lock"
_HELD: dict[tuple[int, int], dict] = {}  # locks of this process (POSIX locks do not exclude their owner)


class RunDirLocked(RuntimeError):
    """Another live process writes into this run directory."""


def _holder(fd: int) -> dict:
    os.lseek(fd, 0, os.SEEK_SET)
    raw = os.read(fd, 4096)
    try:
        out = json.loads(raw.decode()) if raw.strip() else {}
    except (UnicodeDecodeError, json.JSONDecodeError):
        out = {"raw": raw[:200].decode(errors="replace")}
    return out if isinstance(out, dict) else {}


def describe(holder: dict) -> str:
    if not holder:
        return "an unknown process"
    doing = f", {holder['doing']}" if holder.get("doing") else ""
    return (f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')} "
            f"(since {holder.get('started', '?')}{doing})")


class RunLock:
    """``with RunLock(run_dir) as lock:`` (or :meth:`acquire` / :meth:`release`).

    ``lock.stale`` is the holder record of a lock left behind by a process that died (``{}``
    when the last holder released it cleanly).
    """

    def __init__(self, run_dir: Path, doing: str = ""):
        self.path = Path(run_dir) / LOCK_NAME
        self.doing = doing  # what the holder does, named to a refused second process
        self.fd: int | None = None
        self.stale: dict = {}

    def acquire(self) -> RunLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        st = os.fstat(fd)
        key = (st.st_dev, st.st_ino)
        if key in _HELD:  # closing this fd would drop the lock we hold: refuse before touching it
            os.close(fd)
            raise RunDirLocked(f"run directory {self.path.parent} is in use by {describe(_HELD[key])} "
                               f"(this process): one training per run dir")
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _holder(fd)
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirLocked(
                    f"run directory {self.path.parent} is in use by {describe(holder)}: one training "
                    f"per run dir; wait for it, stop it, or choose another --run-dir") from None
            raise
        holder = _holder(fd)  # non-empty: its writer died without releasing
        self.stale = holder
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        if self.doing:
            record["doing"] = self.doing
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(record) + "\n").encode())
        os.fsync(fd)
        self.fd, self.key = fd, key
        _HELD[key] = record
        return self

    def release(self) -> None:
        if self.fd is None:
            return
        import fcntl

        try:
            os.ftruncate(self.fd, 0)
        finally:
            fcntl.lockf(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
            _HELD.pop(self.key, None)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def holds_lock(run_dir: Path) -> bool:
    """Does this process hold the lock of ``run_dir``?"""
    try:
        st = os.stat(Path(run_dir) / LOCK_NAME)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) in _HELD

"""Every exit path ends the process: bounded shutdown of child processes and an exit watchdog.

DataLoader workers ignore SIGINT / SIGTERM (:func:`geosem.train.build.worker_init`: the main
process saves a checkpoint and stops them itself). At interpreter exit ``multiprocessing`` sends
its daemonic children SIGTERM and joins them *without a timeout*, so a worker still alive after
an error (its iterator kept alive by the traceback) hung the process forever. Hence:

- :func:`shutdown_loader_iter` ends the workers of one DataLoader iterator: torch's own
  shutdown (done event, join), then SIGKILL for any worker still alive after ``timeout_s``;
- :func:`reap_children` does the same for every child process still alive when a command ends;
- :func:`arm_exit_watchdog`, armed by ``geosem`` as a command returns, ends a process whose
  exit still hangs after ``GEOSEM_EXIT_WATCHDOG_S`` seconds (default 20): it writes every
  thread's stack to stderr and calls ``os._exit`` with the command's exit status.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import sys
import threading
import time

DEFAULT_WATCHDOG_S = 20.0
JOIN_TIMEOUT_S = 5.0


def _kill_if_alive(proc) -> bool:
    """SIGKILL a ``multiprocessing.Process`` that is still alive; True when it had to be killed."""
    try:
        if proc.is_alive() and proc.pid:
            os.kill(proc.pid, signal.SIGKILL)
            proc.join(1.0)
            return True
    except (OSError, ValueError, AssertionError):  # gone already, closed, or not our child
        pass
    return False


def shutdown_loader_iter(it, timeout_s: float = JOIN_TIMEOUT_S) -> int:
    """End the worker processes of a DataLoader iterator ``it`` (any object: a single-process
    iterator or None is a no-op). Returns how many workers had to be killed."""
    workers = list(getattr(it, "_workers", None) or [])
    if not workers:
        return 0
    done = threading.Event()

    def _polite():
        try:
            it._shutdown_workers()  # sets the done event and joins with torch's own timeout
        except Exception:  # noqa: BLE001 (a broken iterator must not stop the shutdown)
            pass
        done.set()

    t = threading.Thread(target=_polite, name="loader-shutdown", daemon=True)
    t.start()
    done.wait(timeout_s)
    deadline = time.monotonic() + 0.5
    for w in workers:
        w.join(max(0.0, deadline - time.monotonic()))
    return sum(_kill_if_alive(w) for w in workers)


def reap_children(timeout_s: float = JOIN_TIMEOUT_S) -> int:
    """Join every live ``multiprocessing`` child for at most ``timeout_s`` in all, then SIGKILL
    the ones left (a DataLoader worker ignores SIGTERM). Returns how many were killed."""
    import multiprocessing

    children = multiprocessing.active_children()
    deadline = time.monotonic() + timeout_s
    for c in children:
        if c.daemon:  # loader workers: nothing to wait for once their parent is done with them
            continue
        c.join(max(0.0, deadline - time.monotonic()))
    return sum(_kill_if_alive(c) for c in children)


def watchdog_seconds() -> float:
    raw = os.environ.get("GEOSEM_EXIT_WATCHDOG_S", "")
    try:
        return float(raw) if raw else DEFAULT_WATCHDOG_S
    except ValueError:
        return DEFAULT_WATCHDOG_S


def arm_exit_watchdog(code: int, seconds: float | None = None) -> threading.Thread | None:
    """A daemon thread that, unless the process has exited by then, writes every thread's stack
    to stderr and ends the process with ``os._exit(code)`` after ``seconds`` (default
    :func:`watchdog_seconds`; 0 or less: no watchdog)."""
    seconds = watchdog_seconds() if seconds is None else seconds
    if seconds <= 0:
        return None

    def _fire():
        time.sleep(seconds)
        try:
            sys.stderr.write(f"geosem: the process did not exit {seconds:.0f} s after its command ended "
                             f"(exit status {code}); forcing the exit. Stacks:\n")
            sys.stderr.flush()
            faulthandler.dump_traceback(all_threads=True)
            reap_children(0.0)
        finally:
            os._exit(code)

    t = threading.Thread(target=_fire, name="exit-watchdog", daemon=True)
    t.start()
    return t

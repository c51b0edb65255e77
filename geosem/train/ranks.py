"""Agreement between the processes of a run: one decision on rank 0, shared with the others.

Each helper is a no-op with one process (or before a process group exists, where it runs on
every process as in a one-process run):

- :func:`on_main` runs a function on rank 0 and broadcasts its result, or its exception, which
  every rank then raises (no rank is left waiting in a collective for a rank that failed);
- :func:`check_shared_dir`: rank 0 writes a nonce file into the run dir, the others read it, so
  a run dir that is not one shared file system (a node-local ``/tmp``) stops before step 1;
- :func:`assert_same` checks that every rank holds the same value (the resumed step);
- :func:`max_over_ranks` is the elementwise maximum of a few floats (step times, memory).
"""

from __future__ import annotations

import os
import secrets
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any


def _group() -> tuple[int, int] | None:
    """``(rank, world)`` of the process group, or None without one (or with one process)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return None
    return dist.get_rank(), dist.get_world_size()


def host_tag() -> str:
    """``<host>-<pid>-<rank>``: names a file this process writes (container pids repeat across nodes)."""
    from devices import dist_env

    return f"{socket.gethostname()}-{os.getpid()}-{dist_env().rank}"


def on_main(fn: Callable[[], Any]) -> Any:
    """``fn()`` on rank 0, its result (or exception) on every rank."""
    g = _group()
    if g is None:
        return fn()
    import torch.distributed as dist

    box: list[Any] = [None, None]
    if g[0] == 0:
        try:
            box[0] = fn()
        except Exception as e:  # noqa: BLE001 (re-raised on every rank below)
            box[1] = e
    dist.broadcast_object_list(box, src=0)
    if box[1] is not None:
        raise box[1]
    return box[0]


def gather(value: Any) -> list[Any]:
    """``value`` of every rank, in rank order (``[value]`` without a process group)."""
    g = _group()
    if g is None:
        return [value]
    import torch.distributed as dist

    out: list[Any] = [None] * g[1]
    dist.all_gather_object(out, value)
    return out


class NotSharedError(OSError):
    """The run dir is not the same folder on every process (not a shared file system)."""


def check_shared_dir(run_dir: Path) -> None:
    """Rank 0 writes ``.shared_fs-<nonce>``; every rank must read it (NotSharedError names those
    that cannot, with their hosts); rank 0 then removes it."""
    g = _group()
    if g is None:
        return
    import torch.distributed as dist

    def write() -> str:
        nonce = secrets.token_hex(8)
        path = Path(run_dir) / f".shared_fs-{nonce}"
        path.write_text(nonce)
        return nonce

    nonce = on_main(write)
    path = Path(run_dir) / f".shared_fs-{nonce}"
    try:
        seen = path.read_text() == nonce
    except OSError:
        seen = False
    views = gather((seen, socket.gethostname()))
    dist.barrier()
    if g[0] == 0:
        path.unlink(missing_ok=True)
    blind = [f"rank {r} on {host}" for r, (ok, host) in enumerate(views) if not ok]
    if blind:
        raise NotSharedError(
            f"run dir {run_dir} is not shared by all processes: {', '.join(blind)} cannot read the file "
            f"rank 0 (on {views[0][1]}) wrote there; put --run-dir (and run.out_dir) on a file system every "
            f"node mounts at the same path (NFS, Lustre, GPFS), not a node-local disk")


def assert_same(what: str, value: Any) -> None:
    """RuntimeError listing every rank's value when they differ."""
    values = gather(value)
    if any(v != values[0] for v in values):
        listed = ", ".join(f"rank {r}: {v}" for r, v in enumerate(values))
        raise RuntimeError(f"the processes disagree on {what}: {listed}")


def max_over_ranks(values: list[float], device) -> list[float]:
    """Elementwise maximum over the ranks (one all-reduce); the values themselves alone."""
    if _group() is None:
        return list(values)
    import torch
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64 if device.type == "cpu" else torch.float32, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return t.tolist()

"""Pickle-free serialisation of nested state (optimizer, scheduler, RNG) as safetensors + JSON.

:func:`split_state` turns a nested structure of dicts / lists / tuples / tensors / numpy arrays /
JSON scalars into ``(tensors, skeleton)``: every tensor goes into a flat ``{key: Tensor}`` dict
(saved with safetensors) and is replaced in the JSON skeleton by ``{"__tensor__": key}``. Dicts
with non-string keys (an optimizer's integer parameter ids), tuples and numpy arrays are tagged
so that :func:`join_state` restores the exact types. Loading never unpickles anything.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file


def split_state(obj: Any, prefix: str = "s") -> tuple[dict[str, torch.Tensor], Any]:
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _split(obj, prefix, tensors)
    return tensors, skeleton


def _split(obj: Any, key: str, out: dict[str, torch.Tensor]) -> Any:
    if isinstance(obj, torch.Tensor):
        out[key] = obj.detach().cpu().contiguous()
        return {"__tensor__": key}
    if isinstance(obj, np.ndarray):
        out[key] = torch.from_numpy(np.ascontiguousarray(obj).copy())
        return {"__ndarray__": key}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: _split(v, f"{key}.{k}", out) for k, v in obj.items()}
        return {"__dict__": [[k, _split(v, f"{key}.{i}", out)] for i, (k, v) in enumerate(obj.items())]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_split(v, f"{key}.{i}", out) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_split(v, f"{key}.{i}", out) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot serialise {type(obj).__name__} at '{key}' without pickle")


def join_state(skeleton: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(skeleton, list):
        return [join_state(v, tensors) for v in skeleton]
    if not isinstance(skeleton, dict):
        return skeleton
    if "__tensor__" in skeleton:
        return tensors[skeleton["__tensor__"]]
    if "__ndarray__" in skeleton:
        return tensors[skeleton["__ndarray__"]].numpy()
    if "__tuple__" in skeleton:
        return tuple(join_state(v, tensors) for v in skeleton["__tuple__"])
    if "__dict__" in skeleton:
        return {k: join_state(v, tensors) for k, v in skeleton["__dict__"]}
    return {k: join_state(v, tensors) for k, v in skeleton.items()}


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=False))
    _fsync_file(path)


def write_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata=metadata)
    _fsync_file(path)


def save_state(folder: Path, name: str, obj: Any) -> None:
    """``<name>.safetensors`` + ``<name>.json`` holding ``obj``."""
    tensors, skeleton = split_state(obj, name)
    write_tensors(folder / f"{name}.safetensors", tensors)
    write_json(folder / f"{name}.json", skeleton)


def load_state(folder: Path, name: str) -> Any:
    js, st = folder / f"{name}.json", folder / f"{name}.safetensors"
    for path in (js, st):
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint file missing: {path}")
    try:
        skeleton = json.loads(js.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{js}: corrupt JSON ({e})") from e
    return join_state(skeleton, load_file(str(st)))


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_dir(tmp: Path, final: Path, tag: str) -> None:
    """Rename the folder ``tmp`` to ``final``; an existing ``final`` is moved aside to
    ``.<name>.old-<tag>`` first and then removed (a kill in between leaves ``final`` absent,
    never half written)."""
    import shutil

    if not final.exists():
        os.replace(tmp, final)
        return
    old = final.with_name(f".{final.name}.old-{tag}")
    shutil.rmtree(old, ignore_errors=True)
    os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def writer_gone(tag: str, host: str) -> bool:
    """Whether the writer named by ``tag`` (``<host>-<pid>``) was a process of this host that no
    longer exists. A writer of another host, or one whose pid cannot be probed, is not gone."""
    name, _, pid = tag.rpartition("-")
    if name != host or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except OSError:  # PermissionError: the pid is alive, another user's
        return False
    return False


def remove_dead_writers(final: Path, host: str) -> None:
    """The leftovers of writers of ``final`` (by :func:`atomic_dir`) killed on this host: a folder
    moved aside between the two renames of :func:`replace_dir` goes back to ``final`` when
    ``final`` is absent (else it is removed), and a temporary folder is removed. A living
    writer's folders, and those of other hosts, are left alone."""
    import glob
    import shutil

    for kind in ("old", "tmp"):  # "old" first: it may have to become final again
        prefix = f".{final.name}.{kind}-"
        for p in sorted(final.parent.glob(f"{glob.escape(prefix)}*")):
            if not writer_gone(p.name[len(prefix):], host):
                continue
            if kind == "old" and not final.exists():
                os.replace(p, final)  # the complete old folder of a kill between the renames
            else:
                shutil.rmtree(p, ignore_errors=True)


@contextmanager
def atomic_dir(final: Path) -> Iterator[Path]:
    """``with atomic_dir(out) as tmp:`` write a folder's files into ``tmp`` (a hidden sibling
    named after this host and process); on success ``tmp`` replaces ``out`` by renames, on an
    error it is removed. A reader therefore sees the old folder, or the new one complete. The
    leftovers of earlier writers killed on this host go first (:func:`remove_dead_writers`)."""
    import shutil
    import socket

    final = Path(final)
    host = socket.gethostname()
    tag = f"{host}-{os.getpid()}"
    tmp = final.with_name(f".{final.name}.tmp-{tag}")
    final.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_writers(final, host)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    fsync_dir(tmp)
    replace_dir(tmp, final, tag)
    fsync_dir(final.parent)

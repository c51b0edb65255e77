"""Precision regions: BF16 autocast for features, FP32 for losses and the pose solver.

- :func:`feature_region` autocasts to BF16 on the resolved device type (``cpu``, ``cuda``,
  ``npu``). Where BF16 is unsupported (a GPU older than Ampere) it runs in FP32 with a
  one-time warning, or raises :class:`BF16Unsupported` with ``strict=True``.
- :func:`fp32_region` / :func:`fp32` disable autocast (``torch.autocast(t, enabled=False)``
  for every device type where it is on) and upcast floating inputs (tensors, also inside
  dicts, lists, tuples and dataclasses) to float32.

Rules for code in the FP32 region: never use float64 (NPUs have no float64 kernels worth the
name; float64 inputs are *down*-cast to float32 here on purpose), and never let
``linalg.svd`` / ``linalg.det`` / solves see a low-precision tensor (NPU ``linalg_svd``
accepts float32 only; ``det``/LU/solve fall back to the CPU on NPU). Keep sampling grids in
float32: BF16 has about 128 values in [0.5, 1).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack, contextmanager
from typing import Any

import torch

from devices.resolve import as_device_type, parse_device_spec, resolve_device

_AUTOCAST_TYPES = ("cpu", "cuda", "npu")
_WARNED: set[str] = set()


class BF16Unsupported(RuntimeError):
    """BF16 autocast was required (``strict=True``) on a device that cannot run it."""


def bf16_supported(device: object = "auto") -> bool:
    """Whether ``device`` runs BF16 natively (CPU: always; CUDA: compute capability >= 8.0)."""
    kind, index = parse_device_spec(device)
    if kind == "auto":
        kind, index = resolve_device("auto").type, None
    if kind == "cpu":
        return True
    if kind == "cuda":
        if not torch.cuda.is_available():
            return False
        with torch.cuda.device(index if index is not None else torch.cuda.current_device()):
            return bool(torch.cuda.is_bf16_supported(including_emulation=False))
    if kind == "npu":
        npu = getattr(torch, "npu", None)
        check = getattr(npu, "is_bf16_supported", None)
        return bool(check()) if check is not None else npu is not None
    return False


def _warn_once(key: str, message: str) -> None:
    if key not in _WARNED:
        _WARNED.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=4)


@contextmanager
def feature_region(device: object = "auto", *, strict: bool = False) -> Iterator[None]:
    """Autocast to BF16 on ``device``'s type; see the module docstring for the fallback."""
    kind = as_device_type(device)
    if bf16_supported(device):
        with torch.autocast(kind, dtype=torch.bfloat16):
            yield
        return
    message = f"BF16 is not supported on {device}"
    if strict:
        raise BF16Unsupported(message + "; use a device with BF16 (CUDA compute capability >= 8.0) "
                              "or call feature_region(..., strict=False) to run it in FP32")
    _warn_once(kind, message + "; the feature region runs in FP32")
    if _autocast_available(kind):
        with torch.autocast(kind, enabled=False):
            yield
    else:
        yield


def _autocast_available(kind: str) -> bool:
    try:
        return bool(torch.amp.is_autocast_available(kind))
    except RuntimeError:  # the npu type before torch_npu is loaded
        return False


def _autocast_on(kind: str) -> bool:
    return _autocast_available(kind) and torch.is_autocast_enabled(kind)


def to_fp32(obj: Any) -> Any:
    """``obj`` with every floating tensor (also inside containers) cast to float32."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() and obj.dtype != torch.float32 else obj
    if isinstance(obj, Mapping):
        items = {k: to_fp32(v) for k, v in obj.items()}
        try:
            return items if type(obj) is dict else type(obj)(items)
        except TypeError:
            return items
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):  # namedtuple
        return type(obj)(*(to_fp32(v) for v in obj))
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_fp32(v) for v in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {f.name: to_fp32(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
        changed = {k: v for k, v in changes.items() if v is not getattr(obj, k)}
        return dataclasses.replace(obj, **changed) if changed else obj
    return obj


@contextmanager
def fp32_region(*tensors: Any, device: object = None) -> Iterator[Any]:
    """Disable autocast and yield the inputs upcast to float32.

    Yields ``None`` without inputs, the single upcast input with one, else a tuple::

        with fp32_region(pred, batch) as (pred, batch):
            loss = criterion(pred, batch)

    ``device`` adds a device type to disable even if its autocast is not on yet.
    """
    kinds = {k for k in _AUTOCAST_TYPES if _autocast_on(k)}
    if device is not None and _autocast_available(as_device_type(device)):
        kinds.add(as_device_type(device))
    with ExitStack() as stack:
        for kind in sorted(kinds):
            stack.enter_context(torch.autocast(kind, enabled=False))
        values = tuple(to_fp32(t) for t in tensors)
        yield None if not values else values[0] if len(values) == 1 else values


def fp32(fn: Callable | None = None, *, device: object = None) -> Callable:
    """Decorator: run ``fn`` in the FP32 region with its arguments upcast (``@fp32`` or ``@fp32()``)."""

    def wrap(f: Callable) -> Callable:
        @functools.wraps(f)
        def inner(*args: Any, **kwargs: Any) -> Any:
            with fp32_region(device=device):
                return f(*to_fp32(args), **to_fp32(kwargs))

        return inner

    return wrap(fn) if fn is not None else wrap

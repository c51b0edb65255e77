"""Resolve ``auto | npu | cuda | cpu`` (optionally ``npu:3`` / ``cuda:1``) to a torch device.

``auto`` prefers an NPU, then CUDA, then the CPU, and records why it skipped each accelerator.
An explicitly requested backend that cannot be used raises :class:`DeviceUnavailable` saying
why and what to do. Without an explicit index an accelerator's index is the launcher's
``LOCAL_RANK`` (0 outside a distributed launch).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from devices.dist import BACKENDS, dist_env
from devices.npu import probe_npu

DEVICE_TYPES = ("auto", "npu", "cuda", "cpu")
_SPEC_HELP = "expected auto | npu | cuda | cpu, optionally with an index (npu:3, cuda:1)"


class DeviceUnavailable(RuntimeError):
    """The requested device cannot be used; the message says why and what to do."""


@dataclass(frozen=True)
class ResolvedDevice:
    """A resolved device with the reasons ``auto`` skipped the backends it preferred."""

    device: torch.device
    requested: str = "auto"
    reasons: tuple[str, ...] = ()

    @property
    def type(self) -> str:
        return self.device.type

    @property
    def index(self) -> int | None:
        return self.device.index

    def __str__(self) -> str:
        return str(self.device)


def parse_device_spec(spec: object) -> tuple[str, int | None]:
    """``'npu:3' -> ('npu', 3)``, ``'auto' -> ('auto', None)``; bad specs raise ValueError."""
    if isinstance(spec, ResolvedDevice):
        return spec.type, spec.index
    if isinstance(spec, torch.device):
        return spec.type, spec.index
    if not isinstance(spec, str):
        raise ValueError(f"device must be a string, got {type(spec).__name__} {spec!r}; {_SPEC_HELP}")
    text = spec.strip().lower()
    kind, sep, idx = text.partition(":")
    if kind not in DEVICE_TYPES or (sep and not idx.isdigit()) or (kind == "auto" and sep):
        raise ValueError(f"unknown device {spec!r}; {_SPEC_HELP}")
    return kind, (int(idx) if sep else None)


def as_device_type(device: object) -> str:
    """The device type (``'cpu'``, ``'cuda'``, ``'npu'``) of a spec, torch.device or ResolvedDevice."""
    kind, _ = parse_device_spec(device)
    if kind == "auto":
        return resolve_device("auto").type
    return kind


def dist_backend(device: object) -> str:
    """``torch.distributed`` backend for a device: npu -> hccl, cuda -> nccl, cpu -> gloo."""
    kind = as_device_type(device)
    if kind not in BACKENDS:
        raise ValueError(f"no distributed backend for device type {kind!r}; known: {', '.join(BACKENDS)}")
    return BACKENDS[kind]


def _pick_index(kind: str, index: int | None, count: int) -> int:
    if index is None:
        index, source = dist_env().local_rank, "LOCAL_RANK"
    else:
        source = "the requested index"
    if index >= count:
        raise DeviceUnavailable(
            f"{kind}:{index} requested ({source}) but only {count} {kind.upper()} device(s) are visible; "
            f"pass an index below {count} or check the visible-device variable")
    return index


def _cuda_reason() -> str | None:
    if torch.version.cuda is None and getattr(torch.version, "hip", None) is None:
        return (f"this torch build has no CUDA support (torch {torch.__version__}); install a CUDA "
                f"build of torch to use a GPU")
    if not torch.cuda.is_available():
        visible = os.environ.get("CUDA_VISIBLE_DEVICES", "<unset>")
        return (f"torch has CUDA {torch.version.cuda} but no CUDA device is visible "
                f"(CUDA_VISIBLE_DEVICES={visible}); check `nvidia-smi` and the driver")
    return None


def _try_npu(index: int | None) -> tuple[torch.device | None, str | None]:
    probe = probe_npu()
    if not probe.available:
        return None, probe.reason
    return torch.device("npu", _pick_index("npu", index, probe.count)), None


def _try_cuda(index: int | None) -> tuple[torch.device | None, str | None]:
    reason = _cuda_reason()
    if reason is not None:
        return None, reason
    return torch.device("cuda", _pick_index("cuda", index, torch.cuda.device_count())), None


def resolve_device(spec: object = "auto") -> ResolvedDevice:
    """Resolve ``spec``; see the module docstring. Raises DeviceUnavailable or ValueError."""
    if isinstance(spec, ResolvedDevice):
        return spec
    kind, index = parse_device_spec(spec)
    requested = str(spec)
    if kind == "cpu":
        return ResolvedDevice(torch.device("cpu"), requested)
    tries = {"npu": _try_npu, "cuda": _try_cuda}
    if kind != "auto":
        device, reason = tries[kind](index)
        if device is None:
            raise DeviceUnavailable(f"device {requested!r} is unavailable: {reason}")
        return ResolvedDevice(device, requested)
    reasons = []
    for name, attempt in tries.items():
        device, reason = attempt(None)
        if device is not None:
            return ResolvedDevice(device, requested, tuple(reasons))
        reasons.append(f"{name}: {reason}")
    return ResolvedDevice(torch.device("cpu"), requested, tuple(reasons))

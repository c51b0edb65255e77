"""Throughput, FLOPs, memory and the run summary: the numbers a cluster user reads in train.log.

- **Timing.** samples/s, ETA and TFLOPS use the *training* time of a log interval: the wall time
  less the validation and checkpoint time spent in it (:class:`Meter`). Step data and compute
  times are logged for rank 0 and as the maximum over the ranks (the slowest rank sets the pace).
- **FLOPs.** One count, at the first step of a session: ``torch.utils.flop_counter.FlopCounterMode``
  over rank 0's first micro-step (forward and backward), divided by its samples; a step's FLOPs
  are that times the global batch. TFLOPS is per device; MFU divides it by the device's dense
  peak (:data:`PEAK_TFLOPS`, BF16 with ``train.mixed_precision=bf16``, else FP32; the
  ``GEOSEM_PEAK_TFLOPS`` variable overrides it). A device without a known peak (the CPU, an
  Ascend NPU) gets no MFU, and the log says so once.
- **Memory.** Per log interval: the allocator's reserved bytes, their share of the device's
  capacity and the peak allocated since the previous log (the peak is reset after each log),
  each the maximum over the ranks. On the CPU: the process RSS and the host's memory.
- **Summary.** ``<run>/summary.json`` at every exit of :func:`geosem.train.fit.fit`: exit
  reason (finished, stop_at_step, the signal, or the error), steps, wall time, samples/s, peak
  memory, the last logged metrics and the best checkpoint.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import torch

# dense (no sparsity) peak TFLOPS per device: (BF16 tensor, FP32 non-tensor), vendor data sheets;
# the first name that occurs in the device name wins (so "H100 PCIe" before "H100")
PEAK_TFLOPS: dict[str, tuple[float, float]] = {
    "H100 PCIe": (756.0, 51.0), "H100": (989.0, 67.0), "H200": (989.0, 67.0), "H800": (989.0, 67.0),
    "A100": (312.0, 19.5), "A800": (312.0, 19.5), "L40S": (362.0, 91.6),
}


def device_name(device: torch.device) -> str:
    if device.type == "cpu":
        return "cpu"
    module = getattr(torch, device.type, None)
    try:
        return str(module.get_device_name(device))
    except Exception:  # noqa: BLE001 (a name is only a label)
        return device.type


def peak_tflops(device: torch.device, bf16: bool) -> tuple[float | None, str]:
    """``(dense peak TFLOPS of one device, where it came from)``; ``None`` with the reason."""
    env = os.environ.get("GEOSEM_PEAK_TFLOPS", "").strip()
    if env:
        try:
            return float(env), "GEOSEM_PEAK_TFLOPS"
        except ValueError:
            return None, f"GEOSEM_PEAK_TFLOPS={env!r} is not a number"
    name = device_name(device)
    for key, (p16, p32) in PEAK_TFLOPS.items():
        if key.lower() in name.lower():
            return (p16 if bf16 else p32), f"{name} ({'BF16' if bf16 else 'FP32'} dense peak)"
    return None, (f"no peak FLOPS known for device {name!r} (known: {', '.join(PEAK_TFLOPS)}); set "
                  f"GEOSEM_PEAK_TFLOPS=<dense peak TFLOPS of one device> to get MFU")


def memory_capacity(device: torch.device) -> int:
    """Bytes of the device's memory (the host's physical memory for the CPU); 0 when unknown."""
    try:
        if device.type == "cpu":
            return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        return int(getattr(torch, device.type).get_device_properties(device).total_memory)
    except Exception:  # noqa: BLE001 (unknown: no percentage)
        return 0


def count_flops(fn) -> tuple[object, int]:
    """``(fn(), FLOPs it ran)`` (forward and, when ``fn`` runs it, backward)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        out = fn()
    return out, int(counter.get_total_flops())


def hms(seconds: float) -> str:
    if not seconds == seconds or seconds == float("inf"):  # NaN / inf
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Meter:
    """Sums over the steps since the last scalar log; ``excluded_s``: validation / checkpoint time."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.n, self.terms, self.data_s, self.compute_s, self.t0 = 0, {}, 0.0, 0.0, time.perf_counter()
        self.excluded_s, self.grad_norm, self.norms = 0.0, None, 0

    def add(self, terms: dict, data_s: float, compute_s: float, grad_norm: torch.Tensor | None = None):
        self.n += 1
        self.data_s += data_s
        self.compute_s += compute_s
        for k, v in terms.items():
            self.terms[k] = self.terms.get(k, 0.0) + v
        if grad_norm is not None:  # a device tensor: summed without a host sync
            g = grad_norm.detach().float()
            self.grad_norm = g if self.grad_norm is None else self.grad_norm + g
            self.norms += 1

    def train_s(self) -> float:
        """Wall time of the interval without its validation and checkpoint time."""
        return max(time.perf_counter() - self.t0 - self.excluded_s, 1e-9)


class RunStats:
    """What the summary needs, kept over the session by :func:`geosem.train.fit.fit`."""

    def __init__(self):
        self.t0 = time.perf_counter()
        self.train_s, self.samples, self.peak_bytes = 0.0, 0, 0
        self.last: dict[str, float] = {}
        self.last_val: dict[str, float] = {}

    def wall_s(self) -> float:
        return time.perf_counter() - self.t0


def write_summary(path: Path, tr, stats: RunStats, reason: str, code: int | None) -> Path:
    """``summary.json`` (see the module docstring); written atomically."""
    s = tr.state if tr is not None else None
    ckpts = Path(path).parent / "checkpoints"
    best = ckpts / "best"
    data = {
        "exit_reason": reason, "exit_code": code,
        "steps": s.global_step if s else 0, "total_steps": getattr(tr, "total_steps", None),
        "epoch": s.epoch if s else 0, "samples_seen": s.samples_seen if s else 0,
        "wall_s": round(stats.wall_s(), 3), "train_s": round(stats.train_s, 3),
        "samples_per_s": stats.samples / stats.train_s if stats.train_s > 0 else None,
        "peak_memory_mib": stats.peak_bytes / 2**20 if stats.peak_bytes else None,
        "final_metrics": stats.last, "final_validation": stats.last_val,
        "best_checkpoint": str(best.resolve()) if best.exists() else None,
        "best_val_loc_mean_m": (s.best_val if s and s.best_step >= 0 else None),
        "best_step": s.best_step if s else -1, "last_checkpoint": s.last_checkpoint if s else "",
        "bad_steps_total": s.bad_total if s else 0,
    }
    tmp = Path(path).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1, default=str))
    os.replace(tmp, path)
    return Path(path)

"""The machine fingerprint: everything besides the code, the config and the data that decides the
float rounding of a run (docs/training.md, "Reproducibility contract").

Two runs of the same config are bit for bit identical at an equal fingerprint ``digest``; across
fingerprints they agree within the measured tolerances of the docs. Recorded by ``geosem env``
(and so in every run's ``env.json``) and in every evaluation's ``metrics.json`` (``meta``).

Fields: the torch build (version, git revision, ``torch.__config__.show()``: compiler, BLAS /
LAPACK, oneDNN, MKL, OpenMP), the CPU (model name, ISA flags from ``/proc/cpuinfo``, torch's
dispatched capability ``torch.backends.cpu.get_cpu_capability()``), the thread counts (torch intra-
and inter-op, ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``), the accelerator (model, compute
capability, driver and runtime versions: CUDA / cuDNN / NCCL, or torch-npu / CANN) and the
determinism flags (deterministic algorithms, cuDNN, TF32, float32 matmul precision, oneDNN).
``digest`` hashes the fields that change rounding (not paths or host names).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
from pathlib import Path
from typing import Any

# ISA flags of /proc/cpuinfo that decide which vector kernels run (x86: SSE / AVX / AMX ...;
# Arm: NEON / SVE / dot products ...); the other flags (virtualisation, bugs, ...) do not
ISA_FLAG = re.compile(
    r"^(sse\d?|ssse3|sse4_[12]|avx\w*|fma\w*|f16c|amx\w*|bmi\d|popcnt|"
    r"asimd\w*|neon|sve\w*|fp16|fphp|bf16|i8mm|dotprod|sme\d?|sme_\w+)$"
)
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def cpu_info(path: str = "/proc/cpuinfo") -> dict[str, Any]:
    """``model``, ``isa_flags`` (sorted) and ``logical_cpus`` of this machine's CPU."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and value.strip():
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = {f for f in value.split() if ISA_FLAG.match(f)}
    return {
        "model": model,
        "machine": platform.machine(),
        "isa_flags": sorted(flags),
        "logical_cpus": os.cpu_count(),
    }


def torch_build(torch: Any) -> dict[str, Any]:
    """Version, git revision, the ``torch.__config__.show()`` text and the build lines parsed from it."""
    show = torch.__config__.show()
    parsed: dict[str, str] = {}
    for line in show.splitlines():
        s = line.strip().lstrip("-").strip()
        for name, pat in (
            ("compiler", r"^(GCC|Clang|MSVC|clang)[^\n]*"),
            ("blas", r"^BLAS_INFO=(.*)"),
            ("lapack", r"^LAPACK_INFO=(.*)"),
            ("mkl", r"^Intel\(R\).*Math Kernel Library.*"),
            ("onednn", r"^(Intel\(R\) MKL-DNN|oneDNN|Intel\(R\) oneDNN).*"),
            ("openmp", r"^OpenMP.*"),
            ("cpu_capability_build", r"^CPU capability usage: (.*)"),
        ):
            m = re.match(pat, s)
            if m and name not in parsed:
                parsed[name] = (
                    m.group(1).strip()
                    if m.groups() and name in ("blas", "lapack", "cpu_capability_build")
                    else s
                )
        m = re.search(r"BLAS_INFO=([^,\s]+)", s)
        if m and "blas" not in parsed:
            parsed["blas"] = m.group(1)
        m = re.search(r"LAPACK_INFO=([^,\s]+)", s)
        if m and "lapack" not in parsed:
            parsed["lapack"] = m.group(1)
    mkldnn = torch.backends.mkldnn
    return {
        "version": torch.__version__,
        "git": getattr(torch.version, "git_version", None),
        "debug": bool(getattr(torch.version, "debug", False)),
        **parsed,
        "mkldnn_available": bool(mkldnn.is_available()),
        "mkldnn_enabled": bool(mkldnn.enabled),
        "mkl_available": bool(torch.backends.mkl.is_available()),
        "openmp_available": bool(torch.backends.openmp.is_available()),
        "config_show": show,
    }


def threads(torch: Any) -> dict[str, Any]:
    return {
        "intra_op": torch.get_num_threads(),
        "inter_op": torch.get_num_interop_threads(),
        **{name: os.environ.get(name) for name in THREAD_VARS},
    }


def _nvidia_driver() -> str | None:
    import shutil
    import subprocess

    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        out = subprocess.run(
            [exe, "--query-gpu=driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None


def accelerator(torch: Any, device: str | None) -> dict[str, Any]:
    """The accelerator ``device`` names (``cuda[:i]`` / ``npu[:i]``; None or ``cpu``: none)."""
    kind = (device or "cpu").split(":")[0]
    index = int(device.split(":")[1]) if device and ":" in device else 0
    if kind == "cuda" and torch.cuda.is_available():
        cap = torch.cuda.get_device_capability(index)
        nccl = None
        try:
            nccl = ".".join(map(str, torch.cuda.nccl.version()))
        except Exception:  # no NCCL in this build
            pass
        return {
            "type": "cuda",
            "model": torch.cuda.get_device_name(index),
            "capability": f"{cap[0]}.{cap[1]}",
            "driver": _nvidia_driver(),
            "runtime": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version(),
            "nccl": nccl,
            "count": torch.cuda.device_count(),
        }
    if kind == "npu":
        from devices.npu import find_cann, probe_npu

        probe = probe_npu()
        name = None
        if probe.module is not None and probe.count:
            try:
                name = probe.module.npu.get_device_name(index)
            except Exception:  # an old torch-npu without it
                name = None
        return {
            "type": "npu",
            "model": name,
            "torch_npu": probe.version,
            "cann": find_cann().version,
            "count": probe.count,
        }
    return {"type": "cpu"}


def determinism(torch: Any) -> dict[str, Any]:
    from devices.dist import deterministic_state

    out = dict(deterministic_state())
    out.update(
        float32_matmul_precision=torch.get_float32_matmul_precision(),
        cuda_matmul_allow_tf32=bool(torch.backends.cuda.matmul.allow_tf32),
        cudnn_allow_tf32=bool(torch.backends.cudnn.allow_tf32),
        mkldnn_deterministic=bool(getattr(torch.backends.mkldnn, "deterministic", False)),
    )
    return out


def machine_fingerprint(device: str | None = None) -> dict[str, Any]:
    """The fingerprint of this process on ``device`` (a resolved device string; None: the CPU)."""
    import numpy
    import torch

    cap = torch.backends.cpu.get_cpu_capability()
    fp: dict[str, Any] = {
        "torch": torch_build(torch),
        "numpy": numpy.__version__,
        "python": platform.python_version(),
        "cpu": {**cpu_info(), "torch_capability": cap},
        "threads": threads(torch),
        "accelerator": accelerator(torch, device),
        "deterministic": determinism(torch),
    }
    fp["digest"] = fingerprint_digest(fp)
    return fp


def fingerprint_digest(fp: dict[str, Any]) -> str:
    """16 hex digits of the fields that change rounding (``digest`` itself and the env-var spelling
    of thread counts excluded: the effective intra / inter-op counts are in)."""
    keep = {k: v for k, v in fp.items() if k != "digest"}
    keep["threads"] = {k: fp["threads"][k] for k in ("intra_op", "inter_op")}
    blob = json.dumps(keep, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def fingerprint_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """``key: a -> b`` for every leaf that differs (``config_show`` as one line; ``digest`` skipped)."""
    out: list[str] = []
    for k in sorted(set(a) | set(b)):
        if k == "digest":
            continue
        va, vb = a.get(k), b.get(k)
        name = f"{prefix}{k}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out += fingerprint_differences(va, vb, name + ".")
        elif va != vb:
            out.append(f"{name}: <differs>" if k == "config_show" else f"{name}: {va} -> {vb}")
    return out


def summary(fp: dict[str, Any]) -> str:
    """One line: digest, torch / BLAS / oneDNN, CPU, capability, threads, accelerator."""
    t, c, th, acc = fp["torch"], fp["cpu"], fp["threads"], fp["accelerator"]
    dev = (
        "cpu"
        if acc["type"] == "cpu"
        else (
            f"{acc['type']} {acc.get('model')} (driver {acc.get('driver')}, runtime {acc.get('runtime')})"
            if acc["type"] == "cuda"
            else f"npu {acc.get('model')} (torch-npu {acc.get('torch_npu')}, CANN {acc.get('cann')})"
        )
    )
    return (
        f"{fp['digest']}: torch {t['version']} (BLAS {t.get('blas', '?')}, {t.get('onednn', 'no oneDNN')}), "
        f"CPU {c['model']} [{c['torch_capability']}], threads {th['intra_op']} intra-op / "
        f"{th['inter_op']} inter-op (OMP_NUM_THREADS={th['OMP_NUM_THREADS'] or '<unset>'}), {dev}"
    )

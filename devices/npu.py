"""Probing torch-npu and Ascend CANN without letting a broken install break CPU / CUDA use.

``torch_npu`` is imported only here, explicitly, when an NPU is asked for or probed. Three
failure modes are told apart, each with what to do:

- torch-npu is not installed;
- torch-npu is installed but fails to import (almost always CANN missing, or its
  ``set_env.sh`` not sourced: ``ImportError: libhccl.so: cannot open shared object file``);
- torch-npu imports but sees no NPU (driver, ``ASCEND_RT_VISIBLE_DEVICES``).
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

CANN_ENV_VARS = ("ASCEND_TOOLKIT_HOME", "ASCEND_HOME_PATH")
CANN_DEFAULT_HOMES = ("/usr/local/Ascend/ascend-toolkit/latest", "/usr/local/Ascend/cann")
# files under a CANN home that carry its version, most specific first
_CANN_VERSION_FILES = (
    "version.cfg",
    "compiler/version.info",
    "runtime/version.info",
    "ascend_toolkit_install.info",
    "*-linux/ascend_toolkit_install.info",
)
_VERSION_RE = re.compile(r"^\s*(?:\w+_)?version\s*=\s*\[?([0-9A-Za-z][^\s:\]]*)",
                         re.IGNORECASE | re.MULTILINE)
_INSTALL_HINT = ("pip install 'geosem[npu]' (torch-npu 2.13.0, paired with torch 2.13.0) "
                 "on an Ascend host with CANN")


@dataclass(frozen=True)
class CannInfo:
    """Where CANN was found (``home`` is None when it was not) and its version if readable."""

    home: str | None
    source: str | None  # the environment variable or default path that gave ``home``
    version: str | None
    searched: tuple[str, ...] = ()

    def describe(self) -> str:
        if self.home is None:
            return "not found (searched " + ", ".join(self.searched) + ")"
        return f"{self.version or 'unknown version'} at {self.home} (from {self.source})"


@dataclass(frozen=True)
class NpuProbe:
    """Outcome of probing torch-npu. ``reason`` is None exactly when an NPU can be used."""

    installed: bool
    version: str | None  # torch-npu distribution version (from metadata, no import needed)
    module: ModuleType | None = None
    error: str | None = None  # the import error text, ``ImportError: libhccl.so: ...``
    count: int = 0
    reason: str | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def available(self) -> bool:
        return self.reason is None


def _read_version(home: Path) -> str | None:
    for pattern in _CANN_VERSION_FILES:
        for path in sorted(home.glob(pattern)):
            try:
                match = _VERSION_RE.search(path.read_text(errors="replace"))
            except OSError:
                continue
            if match:
                return match.group(1)
    return None


def find_cann(environ: dict[str, str] | None = None) -> CannInfo:
    """Locate CANN from ``ASCEND_TOOLKIT_HOME``, ``ASCEND_HOME_PATH``, then the default paths."""
    env = os.environ if environ is None else environ
    candidates = [(env.get(k), f"${k}") for k in CANN_ENV_VARS] + [(p, p) for p in CANN_DEFAULT_HOMES]
    searched = []
    for value, source in candidates:
        if not value:
            searched.append(f"{source} (unset)" if source.startswith("$") else source)
            continue
        searched.append(f"{source}={value}" if source.startswith("$") else source)
        home = Path(value)
        if home.is_dir():
            return CannInfo(str(home), source, _read_version(home), tuple(searched))
    return CannInfo(None, None, None, tuple(searched))


def torch_npu_version() -> str | None:
    try:
        return importlib.metadata.version("torch-npu")
    except importlib.metadata.PackageNotFoundError:
        return None


def _pairing_notes(npu_version: str | None) -> tuple[str, ...]:
    import torch

    torch_release = torch.__version__.split("+")[0]
    if npu_version and npu_version.split("+")[0].split(".post")[0] != torch_release:
        return (f"torch-npu {npu_version} does not match torch {torch.__version__}: torch-npu pins its "
                f"torch exactly (torch-npu 2.13.0 needs torch 2.13.0)",)
    return ()


def _import_failure(version: str | None, err: BaseException) -> NpuProbe:
    error = f"{type(err).__name__}: {err}"
    cann = find_cann()
    cann_hint = (f"CANN {cann.describe()}; check that it matches torch-npu {version or ''} and "
                 f"run `source {cann.home}/set_env.sh`" if cann.home else
                 f"CANN {cann.describe()}; install the CANN toolkit and run "
                 f"`source /usr/local/Ascend/ascend-toolkit/set_env.sh`")
    reason = (f"torch-npu {version or ''} is installed but failed to import ({error}); this usually "
              f"means Ascend CANN is missing or its environment is not loaded. {cann_hint}. On a "
              f"machine without NPUs use --device cpu/cuda or uninstall torch-npu")
    return NpuProbe(True, version, error=error, reason=reason, notes=_pairing_notes(version))


def _probe() -> NpuProbe:
    version = torch_npu_version()
    if "torch_npu" not in sys.modules and importlib.util.find_spec("torch_npu") is None:
        return NpuProbe(False, version, reason=f"torch-npu is not installed; to use an NPU: {_INSTALL_HINT}")
    import torch  # noqa: F401  (torch_npu expects torch to be imported first)

    try:
        module = importlib.import_module("torch_npu")
    except Exception as err:  # ImportError/OSError/RuntimeError from the CANN shared libraries
        return _import_failure(version, err)
    notes = _pairing_notes(version)
    npu = getattr(torch, "npu", None)
    try:
        count = int(npu.device_count()) if npu is not None and npu.is_available() else 0
    except Exception as err:
        return NpuProbe(True, version, module, error=f"{type(err).__name__}: {err}",
                        reason=f"torch-npu imported but querying NPUs failed ({err})", notes=notes)
    if count == 0:
        visible = os.environ.get("ASCEND_RT_VISIBLE_DEVICES", "<unset>")
        reason = (f"torch-npu imported but no NPU is visible (ASCEND_RT_VISIBLE_DEVICES={visible}); "
                  f"check the driver with `npu-smi info` and the visible-device variable")
        return NpuProbe(True, version, module, reason=reason, notes=notes)
    return NpuProbe(True, version, module, count=count, notes=notes)


_CACHE: list[NpuProbe] = []


def probe_npu(refresh: bool = False) -> NpuProbe:
    """Probe torch-npu once per process (``refresh=True`` probes again)."""
    if refresh or not _CACHE:
        _CACHE[:] = [_probe()]
    return _CACHE[0]


def clear_npu_cache() -> None:
    _CACHE.clear()

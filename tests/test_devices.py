"""Device resolution (with a broken fake torch-npu) and the BF16 / FP32 precision regions, on CPU."""

from __future__ import annotations

import importlib
import sys
import warnings
from collections import namedtuple
from dataclasses import dataclass

import pytest
import torch

import devices
import devices.npu as npu_mod
import devices.precision as precision
import devices.resolve as resolve_mod
from devices import (
    BF16Unsupported,
    DeviceUnavailable,
    feature_region,
    find_cann,
    fp32,
    fp32_region,
    parse_device_spec,
    resolve_device,
    to_fp32,
)

BROKEN_MSG = "libhccl.so: cannot open shared object file"


@pytest.fixture
def broken_torch_npu(tmp_path, monkeypatch):
    """A ``torch_npu`` package first on sys.path whose import fails like one without CANN."""
    pkg = tmp_path / "torch_npu"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(f"raise ImportError({BROKEN_MSG!r})\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "torch_npu", raising=False)
    importlib.invalidate_caches()
    npu_mod.clear_npu_cache()
    yield
    npu_mod.clear_npu_cache()


@pytest.fixture
def no_torch_npu(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "torch_npu" else real(n, *a))
    monkeypatch.delitem(sys.modules, "torch_npu", raising=False)
    npu_mod.clear_npu_cache()
    yield
    npu_mod.clear_npu_cache()


def test_package_sets_autoload_default():
    import os

    assert os.environ["TORCH_DEVICE_BACKEND_AUTOLOAD"] in ("0", "1")  # setdefault keeps a user's value
    assert "resolve_device" in dir(devices)
    with pytest.raises(AttributeError):
        _ = devices.no_such_name


@pytest.mark.parametrize("spec, expected", [
    ("auto", ("auto", None)), ("cpu", ("cpu", None)), ("NPU:3", ("npu", 3)), (" cuda:1 ", ("cuda", 1)),
    (torch.device("cpu"), ("cpu", None)),
])
def test_parse_device_spec(spec, expected):
    assert parse_device_spec(spec) == expected


@pytest.mark.parametrize("spec", ["tpu", "npu:x", "cuda:", "auto:0", "", 3])
def test_parse_device_spec_rejects(spec):
    with pytest.raises(ValueError, match="auto \\| npu \\| cuda \\| cpu"):
        parse_device_spec(spec)


def test_cpu_always_resolves():
    dev = resolve_device("cpu")
    assert dev.device == torch.device("cpu") and dev.type == "cpu" and dev.index is None and dev.reasons == ()


def test_auto_falls_back_with_reason_when_npu_not_installed(no_torch_npu):
    dev = resolve_device("auto")
    assert dev.reasons[0].startswith("npu: torch-npu is not installed")
    if not torch.cuda.is_available():
        assert dev.type == "cpu"
        assert dev.reasons[1].startswith("cuda: ")
    with pytest.raises(DeviceUnavailable, match="not installed.*pip install"):
        resolve_device("npu")


def test_broken_torch_npu_auto_falls_back_to_cpu(broken_torch_npu):
    dev = resolve_device("auto")
    assert BROKEN_MSG in dev.reasons[0] and dev.reasons[0].startswith("npu: torch-npu")
    assert "CANN" in dev.reasons[0]
    if not torch.cuda.is_available():
        assert dev.device == torch.device("cpu")
    probe = npu_mod.probe_npu()
    assert probe.installed and probe.module is None and probe.error == f"ImportError: {BROKEN_MSG}"


def test_broken_torch_npu_explicit_npu_raises(broken_torch_npu):
    with pytest.raises(DeviceUnavailable) as info:
        resolve_device("npu:0")
    text = str(info.value)
    assert BROKEN_MSG in text and "failed to import" in text and "set_env.sh" in text
    assert isinstance(info.value, RuntimeError)


def test_cuda_unavailable_says_why():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(DeviceUnavailable, match="cuda:1.*(no CUDA support|no CUDA device)"):
        resolve_device("cuda:1")


def test_index_defaults_to_local_rank_and_is_bounded(monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    assert resolve_mod._pick_index("npu", None, 2) == 1
    assert resolve_mod._pick_index("npu", 0, 2) == 0
    with pytest.raises(DeviceUnavailable, match="LOCAL_RANK.*only 1 NPU"):
        resolve_mod._pick_index("npu", None, 1)
    with pytest.raises(DeviceUnavailable, match="npu:5 requested.*only 2"):
        resolve_mod._pick_index("npu", 5, 2)


def test_find_cann_reads_version(tmp_path):
    (tmp_path / "x86_64-linux").mkdir()
    (tmp_path / "x86_64-linux" / "ascend_toolkit_install.info").write_text("name=x\nversion=8.1.RC1\n")
    info = find_cann({"ASCEND_HOME_PATH": str(tmp_path)})
    assert (info.home, info.source, info.version) == (str(tmp_path), "$ASCEND_HOME_PATH", "8.1.RC1")
    (tmp_path / "compiler").mkdir()
    (tmp_path / "compiler" / "version.info").write_text("Version=8.2.RC1\n")
    assert find_cann({"ASCEND_TOOLKIT_HOME": str(tmp_path)}).version == "8.2.RC1"
    absent = find_cann({"ASCEND_TOOLKIT_HOME": str(tmp_path / "absent")})
    assert absent.home in (None, *npu_mod.CANN_DEFAULT_HOMES)


# ---------------------------------------------------------------- precision regions


def _pair(dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    return torch.randn(4, 8, generator=g, dtype=dtype), torch.randn(8, 3, generator=g, dtype=dtype)


def test_feature_region_computes_matmul_in_bf16():
    a, b = _pair()
    assert (a @ b).dtype == torch.float32
    with feature_region("cpu"):
        assert (a @ b).dtype == torch.bfloat16
    with feature_region(resolve_device("cpu")):
        assert torch.nn.functional.linear(a, b.T).dtype == torch.bfloat16
    assert (a @ b).dtype == torch.float32


def test_fp32_region_nested_in_feature_region():
    a, b = _pair()
    with feature_region("cpu"):
        feats = a @ b
        assert feats.dtype == torch.bfloat16
        with fp32_region(feats, b.T) as (x, y):
            assert x.dtype == y.dtype == torch.float32
            out = x @ y
            assert out.dtype == torch.float32
            assert not torch.is_autocast_enabled("cpu")
        assert torch.is_autocast_enabled("cpu")
        assert (a @ b).dtype == torch.bfloat16  # autocast is back after the FP32 region


def test_fp32_region_yields_single_value_or_none():
    x = torch.ones(2, dtype=torch.bfloat16)
    with fp32_region(x) as y:
        assert y.dtype == torch.float32 and torch.equal(y, torch.ones(2))
    with fp32_region() as nothing:
        assert nothing is None


Pair = namedtuple("Pair", "a b")


@dataclass(frozen=True)
class Pose:
    R: torch.Tensor
    t: torch.Tensor


def test_to_fp32_upcasts_nested_containers():
    bf = torch.ones(2, dtype=torch.bfloat16)
    idx = torch.arange(3)
    obj = {"x": bf, "ls": [bf.half(), (bf.double(), idx)], "nt": Pair(bf, 1), "pose": Pose(bf, bf), "s": "k"}
    out = to_fp32(obj)
    assert out["x"].dtype == torch.float32
    assert out["ls"][0].dtype == torch.float32 and isinstance(out["ls"], list)
    assert out["ls"][1][0].dtype == torch.float32 and isinstance(out["ls"][1], tuple)
    assert out["ls"][1][1] is idx  # integer tensors untouched
    assert isinstance(out["nt"], Pair) and out["nt"].a.dtype == torch.float32 and out["nt"].b == 1
    assert isinstance(out["pose"], Pose) and out["pose"].R.dtype == torch.float32
    assert out["s"] == "k" and obj["x"].dtype == torch.bfloat16  # input not modified


def test_fp32_decorator_upcasts_and_disables_autocast():
    @fp32
    def loss(pred, batch, *, weight):
        assert pred["f"].dtype == batch[0].dtype == weight.dtype == torch.float32
        return (pred["f"] @ batch[0]).sum() * weight

    @fp32()
    def plain(x):
        return x @ x.T

    a, b = _pair()
    with feature_region("cpu"):
        feats = a @ b  # bf16
        value = loss({"f": feats}, [b.T.bfloat16()], weight=torch.tensor(2.0, dtype=torch.bfloat16))
        assert value.dtype == torch.float32
        assert plain(a).dtype == torch.float32
    assert loss.__name__ == "loss"


def test_fp32_region_keeps_gradients():
    x = torch.ones(3, dtype=torch.bfloat16, requires_grad=True)
    with fp32_region(x) as y:
        (y * 2).sum().backward()
    assert x.grad is not None and torch.equal(x.grad.float(), torch.full((3,), 2.0))


def test_feature_region_fallback_and_strict(monkeypatch):
    monkeypatch.setattr(precision, "bf16_supported", lambda device: False)
    monkeypatch.setattr(precision, "_WARNED", set())
    a, b = _pair()
    with pytest.raises(BF16Unsupported, match="BF16 is not supported"):
        with feature_region("cpu", strict=True):
            pass
    with pytest.warns(RuntimeWarning, match="runs in FP32"):
        with feature_region("cpu"):
            assert (a @ b).dtype == torch.float32
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the warning is given once only
        with feature_region("cpu"):
            assert (a @ b).dtype == torch.float32


def test_bf16_supported_on_cpu():
    assert precision.bf16_supported("cpu") is True

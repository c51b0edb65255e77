"""``geosem doctor`` on the CPU: every check passes, the report is one JSON, a failure exits 1."""

import json
import os
import subprocess
import sys

import pytest
import torch

from geosem import doctor


def _args(tmp_path, *extra):
    import argparse

    p = argparse.ArgumentParser()
    doctor.add_arguments(p)
    return p.parse_args(["--device", "cpu", "--small", "--out", str(tmp_path / "doctor.json"), *extra])


@pytest.mark.slow
def test_doctor_passes_on_cpu_with_collectives(tmp_path):
    cmd = [sys.executable, "-m", "geosem", "doctor", "--device", "cpu", "--small",
           "--out", str(tmp_path / "d.json")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp_path,
                         env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rep = json.loads((tmp_path / "d.json").read_text())
    assert rep["ok"] and rep["device"] == "cpu" and rep["env"]["TORCH_NPU_FALLBACK_CPU_DISABLE"] == "1"
    names = {"versions", "grid_sample", "ransac_int64", "topk_ties", "deformable_attention", "batchnorm",
             "fp32_islands", "collectives"}
    assert set(rep["checks"]) == names
    coll = rep["checks"]["collectives"]
    for rank in coll["ranks"]:
        assert rank["world"] == 2 and rank["backend"] == "gloo"
        for k in ("all_reduce", "gather_object", "barrier", "batchnorm_all_reduce", "train_2_steps"):
            assert rank[k]["ok"], (k, rank[k])
        assert "DistributedDataParallel on 2 processes" in rank["train_2_steps"]["engine"]
    assert rep["checks"]["versions"]["report"]["torch"] == torch.__version__
    assert "all checks passed" in res.stdout


def test_doctor_checks_and_report(tmp_path):
    code = doctor.run(_args(tmp_path, "--no-collectives"))
    rep = json.loads((tmp_path / "doctor.json").read_text())
    assert code == 0 and rep["ok"], json.dumps(rep)[:3000]
    c = rep["checks"]
    assert {"with_grid_grad/zeros/grad_grid", "no_grid_grad/border/grad_input"} <= set(c["grid_sample"])
    assert c["ransac_int64"]["randint_2^62"]["max_log2"] > 61.9
    fp = c["fp32_islands"]
    for key in ("grid_sample", "procrustes", "objective_inputs", "loss_terms"):
        assert fp[key]["ok"] and fp[key]["dtypes"], (key, fp[key])
    assert fp["pose_solver_ran"]["ok"] and fp["grads_finite"]["ok"]
    assert "cann" in c["versions"]["report"] and "deepspeed" in json.dumps(c["versions"]["report"])


def test_a_wrong_kernel_is_caught(tmp_path, monkeypatch):
    """A device grid_sample that is 1 % off, or a randint without the high bits, fails."""
    import torch.nn.functional as F

    real = F.grid_sample
    calls = {"n": 0}

    def off_on_device(*a, **k):  # the first call of each pair is the "device" one
        calls["n"] += 1
        out = real(*a, **k)
        return out * 1.01 if calls["n"] % 2 == 1 else out

    monkeypatch.setattr(F, "grid_sample", off_on_device)
    res = doctor.check_grid_sample(torch.device("cpu"), doctor.shapes(True))
    assert not res["with_grid_grad/zeros/forward"]["ok"]
    monkeypatch.setattr(F, "grid_sample", real)

    real_randint = torch.randint

    def randint31(low, high, *a, **k):
        return real_randint(low, min(high, 2**31), *a, **k)

    monkeypatch.setattr(torch, "randint", randint31)
    res = doctor.check_ransac_int64(torch.device("cpu"), doctor.shapes(True))
    assert not res["randint_2^62"]["ok"]


def test_a_failing_check_exits_nonzero(tmp_path, monkeypatch):
    def unsupported(*a, **k):
        raise RuntimeError("aclnnTopk is not implemented for Int64 (a device without the kernel)")

    monkeypatch.setattr(doctor, "check_topk_ties", unsupported)
    monkeypatch.setattr(doctor, "check_fp32_islands", lambda dev, args: {"skipped": {"ok": True}})
    code = doctor.run(_args(tmp_path, "--no-collectives"))
    rep = json.loads((tmp_path / "doctor.json").read_text())
    assert code == 1 and not rep["ok"] and not rep["checks"]["topk_ties"]["ok"]
    assert "aclnnTopk" in rep["checks"]["topk_ties"]["error"]


def test_doctor_is_a_subcommand():
    from geosem.cli import build_parser

    parser, modules = build_parser()
    assert "doctor" in modules

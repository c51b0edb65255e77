"""``geosem doctor``: a pre-flight check before the first run on an accelerator (issue 23).

    geosem doctor --device npu            # paper shapes; writes runs/doctor/doctor.json
    geosem doctor --device cpu --small    # CPU-sized shapes (the test suite)
    python -m geosem.doctor --device cuda --out /tmp/doctor.json

Every check runs on the device and, where it computes something, on the CPU from the same
inputs, and compares (float32 tolerances; integer results exactly):

- ``grid_sample``: bilinear reads of a feature map, forward and backward, with and without
  the gradient to the sampling grid (the lifting, the losses' BEV targets, deformable attention);
- ``ransac_int64``: the RANSAC sampler's int64 draws over its whole ``[0, 2^62)`` range (the
  high bits must be set), their modulo, the ``2^-40``-quantised integer cumulative sum,
  ``searchsorted`` / ``gather`` (``geosem/pose/ransac.py``) and the weighted triplets drawn on
  the device (distinct, in range, first picks in proportion to the weights);
- ``topk_ties``: ``topk`` of rows full of ties: the same values as the CPU, indices that point at them;
- ``deformable_attention``: :class:`geosem.models.deformable.DeformableAttention`, forward and
  backward (weights and inputs);
- ``batchnorm``: :class:`geosem.models.batchnorm.GlobalBatchNorm2d`, forward and backward (its
  all-reduce: in the 2-rank check);
- ``fp32_islands``: one training step of the model (``--config``, at ``--small`` sizes on a
  CPU) on the device, the encoder in the BF16 feature region: every ``grid_sample`` call, the
  Procrustes solver's inputs, the objective's inputs and every loss term are asserted FP32, the
  loss and the gradients finite, and the pose solver (RANSAC) runs;
- ``versions``: torch, torch-npu, CANN, the driver, accelerate, deepspeed, transformers (the
  ``geosem env`` report, plus ``nvidia-smi`` / ``npu-smi``);
- ``collectives``: 2 processes (``torch.distributed.run``) on the device's backend (gloo on a
  CPU; on a host with one device, on the CPU with gloo, and the report says so): all_reduce,
  gather_object, barrier, GlobalBatchNorm2d over 2 ranks against one process on the whole
  batch, and 2 training steps of the ``tiny`` config through ``geosem train``.

On an NPU every check runs with ``TORCH_NPU_FALLBACK_CPU_DISABLE=1`` (set before torch-npu is
imported), so an op without an NPU kernel fails instead of silently running on the CPU. One
JSON report (``--out``); the exit status is 1 when any check failed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

HELP = "pre-flight check of a device: the model's ops vs the CPU, FP32 islands, versions, 2-rank collectives"
os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

VITL14 = dict(
    hidden_size=1024,
    num_hidden_layers=24,
    num_attention_heads=16,
    intermediate_size=4096,
    patch_size=14,
    image_size=518,
)  # DINOv2 ViT-L/14 (random weights: the shapes are what matter)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto | npu[:i] | cuda[:i] | cpu (default auto)")
    p.add_argument(
        "--config",
        default="vigor_cross_unknown_gs_fg2",
        help="the config whose model and shapes are checked (default: the paper's GS-FG2)",
    )
    p.add_argument(
        "--small", action="store_true", help="CPU-sized shapes and the tiny config (the test suite)"
    )
    p.add_argument("--encoder-path", default="", help="real encoder weights (default: a random ViT-L/14)")
    p.add_argument("--out", default="runs/doctor/doctor.json", help="the JSON report")
    p.add_argument("--no-collectives", action="store_true", help="skip the 2-process check")
    p.add_argument("--timeout-s", type=int, default=900, help="limit of the 2-process check")
    p.add_argument("--worker", default="", help=argparse.SUPPRESS)  # one rank of the 2-process check


# ---- shapes ------------------------------------------------------------------------------------------
def shapes(small: bool) -> dict[str, Any]:
    """Tensor sizes of the op checks: the paper's (VIGOR 714 x 1428 panoramas, DINOv2 /14 features
    51 x 102 x 1024, the per-device batch 3 of 24 on 8 devices) or CPU-sized ones."""
    if small:
        return dict(
            b=2,
            c=8,
            h=8,
            w=16,
            n=9,
            nz=3,
            dim=32,
            heads=2,
            points=4,
            rows=4,
            cols=64,
            k=8,
            draws=1 << 14,
            matches=64,
            hyp=32,
        )
    return dict(
        b=3,
        c=1024,
        h=51,
        w=102,
        n=41,
        nz=8,
        dim=256,
        heads=8,
        points=4,
        rows=24,
        cols=4096,
        k=32,
        draws=1 << 20,
        matches=1024,
        hyp=1024,
    )


# ---- comparison helpers -----------------------------------------------------------------------------
def _close(a, b, rtol: float = 1e-4, atol_scale: float = 1e-5) -> tuple[bool, float]:
    """``a`` (device) vs ``b`` (CPU): max |a - b| within ``atol_scale * max|b| + rtol * |b|``."""
    import torch

    a, b = a.detach().float().cpu(), b.detach().float().cpu()
    if a.shape != b.shape:
        return False, math.inf
    if not (torch.isfinite(a).all() and torch.isfinite(b).all()):
        return False, math.nan
    err = (a - b).abs()
    tol = atol_scale * float(b.abs().max().clamp_min(1e-12)) + rtol * b.abs()
    return bool((err <= tol).all()), float(err.max()) if err.numel() else 0.0


def _compare(results: dict, names: list[str], dev_out: list, cpu_out: list, **tol) -> dict:
    out = {}
    for name, a, b in zip(names, dev_out, cpu_out):
        ok, err = _close(a, b, **tol)
        out[name] = {"ok": ok, "max_abs_err": err}
    results.update(out)
    return out


def _all_ok(d: dict) -> bool:
    return all(v["ok"] for v in d.values() if isinstance(v, dict) and "ok" in v)


# ---- op checks ---------------------------------------------------------------------------------------
def check_grid_sample(dev, s: dict) -> dict:
    import torch
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(1)
    fmap = torch.randn(s["b"], s["c"], s["h"], s["w"], generator=g)
    grid = torch.rand(s["b"], s["n"] * s["n"], s["nz"], 2, generator=g) * 2.2 - 1.1  # some outside
    up = torch.randn(s["b"], s["c"], s["n"] * s["n"], s["nz"], generator=g)
    out: dict[str, Any] = {}
    for grid_grad in (False, True):
        for mode, pad, corners in (("bilinear", "zeros", False), ("bilinear", "border", True)):
            res = []
            for d in (dev, torch.device("cpu")):
                x = fmap.to(d).requires_grad_(True)
                gr = grid.to(d).requires_grad_(grid_grad)
                y = F.grid_sample(x, gr, mode=mode, padding_mode=pad, align_corners=corners)
                (y * up.to(d)).sum().backward()
                res.append([y, x.grad] + ([gr.grad] if grid_grad else []))
            tag = f"{'with' if grid_grad else 'no'}_grid_grad/{pad}"
            names = [f"{tag}/forward", f"{tag}/grad_input"] + ([f"{tag}/grad_grid"] if grid_grad else [])
            _compare(out, names, res[0], res[1], rtol=2e-4, atol_scale=2e-5)
    return out


def check_ransac_int64(dev, s: dict) -> dict:
    """The int64 arithmetic of geosem.pose.ransac on the device (NPUs emulate some int64 ops)."""
    import torch

    from geosem.pose import ransac

    out: dict[str, Any] = {}
    gen = torch.Generator(device=dev).manual_seed(3)
    r = torch.randint(0, 2**62, (s["draws"],), generator=gen, device=dev)
    rc = r.cpu()
    out["randint_2^62"] = {
        "ok": r.dtype == torch.int64
        and int(rc.min()) >= 0
        and int(rc.max()) < 2**62
        and int(rc.max()) >= 2**61
        and int((rc >> 40).max()) > 0
        and rc.unique().numel() > 0.99 * rc.numel(),
        "dtype": str(r.dtype),
        "max_log2": math.log2(max(int(rc.max()), 1)),
    }
    bound = torch.randint(1, 2**40, (s["draws"],), generator=torch.Generator().manual_seed(4))
    m_dev = (r % bound.to(dev)).cpu()
    out["modulo"] = {"ok": bool(torch.equal(m_dev, rc % bound))}
    w = torch.rand(s["rows"], s["matches"], generator=torch.Generator().manual_seed(5)) ** 4
    w[:, ::7] = 0.0
    q_all = []
    for d in (dev, torch.device("cpu")):
        wd = w.to(d)
        scale = (2.0**40) / wd.sum(1, keepdim=True).clamp_min(1e-30)
        q = (wd.clamp_min(0) * scale).long()
        cdf = q.cumsum(1)
        probe = torch.linspace(0, 1, 97, dtype=torch.float64)[None].expand(s["rows"], -1)
        targets = (probe * cdf[:, -1:].cpu().double()).long().clamp_max_(2**62).to(d)
        j = torch.searchsorted(cdf, targets, right=True).clamp_max(s["matches"] - 1)
        q_all.append([q.cpu(), cdf.cpu(), j.cpu(), cdf.gather(1, j).cpu()])
    out["quantised_cumsum_searchsorted_gather"] = {"ok": all(torch.equal(a, b) for a, b in zip(*q_all))}
    idx, ok = ransac.weighted_triplets(w.to(dev), s["hyp"], torch.Generator(device=dev).manual_seed(6))
    idx, ok = idx.cpu(), ok.cpu()
    distinct = bool(
        ((idx[..., 0] != idx[..., 1]) & (idx[..., 0] != idx[..., 2]) & (idx[..., 1] != idx[..., 2])).all()
    )
    in_range = bool(((idx >= 0) & (idx < s["matches"])).all())
    hits = w.gather(1, idx.reshape(s["rows"], -1)) > 0  # never a zero-weight entry
    first = torch.zeros(s["rows"], s["matches"]).scatter_add_(1, idx[..., 0], torch.ones(idx.shape[:2]))
    p = w / w.sum(1, keepdim=True)
    expected = p * s["hyp"]
    sigma = (expected * (1 - p)).clamp_min(1e-9).sqrt()
    z = float(((first - expected).abs() / sigma)[expected >= 5].max()) if bool((expected >= 5).any()) else 0.0
    out["weighted_triplets"] = {
        "ok": distinct and in_range and bool(hits.all()) and bool(ok.all()) and z < 6,
        "distinct": distinct,
        "in_range": in_range,
        "max_first_pick_z": z,
    }
    return out


def check_topk_ties(dev, s: dict) -> dict:
    import torch

    x = torch.randint(0, 5, (s["rows"], s["cols"]), generator=torch.Generator().manual_seed(7)).float() / 4
    res = {}
    for sorted_ in (True, False):
        vd, idd = torch.topk(x.to(dev), s["k"], dim=1, sorted=sorted_)
        vc, _ = torch.topk(x, s["k"], dim=1, sorted=True)
        vd, idd = vd.cpu(), idd.cpu()
        same_values = bool(torch.equal(vd.sort(1, descending=True).values, vc))
        points_at = bool(torch.equal(x.gather(1, idd), vd))
        unique = bool(all(row.unique().numel() == s["k"] for row in idd))
        res[f"sorted={sorted_}"] = {
            "ok": same_values and points_at and unique,
            "same_values": same_values,
            "indices_point_at_values": points_at,
            "indices_unique": unique,
        }
    return res


def check_deformable(dev, s: dict) -> dict:
    import copy

    import torch

    from geosem.models.deformable import DeformableAttention

    torch.manual_seed(8)
    m = DeformableAttention(s["dim"], s["heads"], s["points"])
    with torch.no_grad():  # non-trivial offsets and weights (the init has zero weights)
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    g = torch.Generator().manual_seed(9)
    n = s["n"] * s["n"]
    query = torch.randn(s["b"], n, s["dim"], generator=g)
    value = torch.randn(s["b"], s["h"] * s["w"], s["dim"], generator=g)
    ref = torch.rand(s["b"], n, 2, generator=g) * torch.tensor([s["w"], s["h"]])
    res = []
    out: dict[str, Any] = {}
    for d in (dev, torch.device("cpu")):
        md = copy.deepcopy(m).to(d)
        q, v = query.to(d).requires_grad_(True), value.to(d).requires_grad_(True)
        for wrap in (False, True):
            y = md(q, v, (s["h"], s["w"]), ref.to(d), wrap=wrap)
            y.square().sum().backward()
        res.append([y, q.grad, v.grad] + [p.grad for p in md.parameters()])
    names = ["forward", "grad_query", "grad_value"] + [f"grad_{n}" for n, _ in m.named_parameters()]
    _compare(out, names, res[0], res[1], rtol=2e-4, atol_scale=2e-5)
    return out


def check_batchnorm(dev, s: dict) -> dict:
    import copy

    import torch

    from geosem.models.batchnorm import GlobalBatchNorm2d

    bn = GlobalBatchNorm2d(s["c"] if s["c"] <= 256 else 256)
    x = (
        torch.randn(s["b"] * 2, bn.num_features, s["h"], s["w"], generator=torch.Generator().manual_seed(10))
        * 3
        + 1
    )
    res = []
    for d in (dev, torch.device("cpu")):
        m = copy.deepcopy(bn).to(d).train()
        xd = x.to(d).requires_grad_(True)
        y = m(xd)
        (y * y.detach().sin()).sum().backward()
        res.append([y, xd.grad, m.weight.grad, m.running_mean, m.running_var])
    out: dict[str, Any] = {}
    _compare(
        out,
        ["forward", "grad_input", "grad_weight", "running_mean", "running_var"],
        res[0],
        res[1],
        rtol=2e-4,
        atol_scale=2e-5,
    )
    return out


# ---- the FP32 islands in a real training step ---------------------------------------------------------
def model_config(args):
    from geosem.config import load_config

    if args.small:
        return load_config("tiny", ["run.device=cpu"])
    over = []
    if args.encoder_path:
        over.append(f"model.encoder.path={args.encoder_path}")
    else:
        over += [
            "model.encoder.name=dinov2",
            "model.encoder.hf_config={" + ", ".join(f"{k}: {v}" for k, v in VITL14.items()) + "}",
        ]
    return load_config(args.config, over)


def synthetic_batch(cfg, b: int) -> dict:
    """A random batch of the config's sizes with every target the objective needs
    (:mod:`geosem.models.testing`), its images uint8 as the loader gives them (docs/contracts.md)."""
    import torch

    from geosem.models.testing import random_batch, random_targets

    grd_hw = tuple(int(v) for v in cfg.data.grd_size)
    sat_hw = tuple(int(v) for v in cfg.data.sat_size)
    batch = random_targets(random_batch(b, grd_hw, sat_hw, seed=11), grd_hw, sat_hw, seed=12)
    batch["sat_mpp"] = torch.full((b,), 2.0 * float(cfg.model.grid.extent) / sat_hw[0])
    for key in ("grd", "sat"):
        batch[key] = (batch[key] * 255).round().to(torch.uint8)
    batch.update(_index=torch.arange(b), _draw_seed=torch.arange(b, dtype=torch.int64) + 12345, _progress=0.5)
    return batch


def check_fp32_islands(dev, args) -> dict:
    """One training step on the device, recording the dtypes where FP32 is required."""
    import torch
    import torch.nn.functional as F

    from devices import fp32_region
    from geosem.pose import procrustes
    from geosem.train.build import build_model
    from geosem.train.evaluate import call_predict_pose, to_device

    cfg = model_config(args)
    seen: dict[str, set] = {
        "grid_sample": set(),
        "procrustes": set(),
        "objective_inputs": set(),
        "loss_terms": set(),
    }
    real_gs, real_cc = F.grid_sample, procrustes.cross_covariance_terms

    def gs(inp, grid, *a, **k):
        seen["grid_sample"].add(f"{inp.dtype}/{grid.dtype}")
        return real_gs(inp, grid, *a, **k)

    def cc(g, s, c, *a, **k):
        seen["procrustes"].add(f"{g.dtype}/{s.dtype}/{c.dtype}")
        return real_cc(g, s, c, *a, **k)

    F.grid_sample, procrustes.cross_covariance_terms = gs, cc
    try:
        torch.manual_seed(0)
        model = build_model(cfg).to(dev).train()
        b = 2 if args.small else max(1, int(cfg.train.global_batch) // 8)
        batch = to_device(synthetic_batch(cfg, b), dev)
        pred = model(batch)
        with fp32_region(pred, device=dev) as pred32:
            seen["objective_inputs"] = {
                str(v.dtype) for v in pred32.values() if torch.is_tensor(v) and v.is_floating_point()
            }
            losses = model.loss(pred32, batch)
        seen["loss_terms"] = {str(v.dtype) for v in losses.values()}
        losses["total"].backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        grads_finite = bool(all(torch.isfinite(g_).all() for g_ in grads))
        model.eval()
        with torch.no_grad():
            pred = model(batch)
            with fp32_region(pred, device=dev) as pred32:
                pose, ok = call_predict_pose(
                    model, pred32, batch, True, torch.Generator(device=dev).manual_seed(0)
                )
        pose_finite = bool(torch.isfinite(pose.t).all())
    finally:
        F.grid_sample, procrustes.cross_covariance_terms = real_gs, real_cc
    fp32 = "torch.float32"
    out = {
        name: {"ok": bool(v) and all(part == fp32 for d in v for part in d.split("/")), "dtypes": sorted(v)}
        for name, v in seen.items()
    }
    out["loss_finite"] = {
        "ok": bool(torch.isfinite(losses["total"]).item()),
        "total": float(losses["total"].detach()),
    }
    out["grads_finite"] = {"ok": grads_finite and bool(grads), "tensors": len(grads)}
    out["pose_solver_ran"] = {"ok": pose_finite, "solved": int(ok.sum())}
    out["config"] = {
        "ok": True,
        "name": "tiny" if args.small else args.config,
        "batch": b,
        "grd_size": list(cfg.data.grd_size),
        "sat_size": list(cfg.data.sat_size),
    }
    return out


# ---- versions --------------------------------------------------------------------------------------
def versions(dev) -> dict:
    from devices.report import collect_report

    rep = collect_report(str(dev))
    out = {"ok": "torch_import_error" not in rep, "report": rep}
    for tool, cmd in (
        ("nvidia-smi", ["nvidia-smi", "--query-gpu=name,driver_version", "--format=csv,noheader"]),
        ("npu-smi", ["npu-smi", "info"]),
    ):
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
            out[tool] = (
                res.stdout.strip().splitlines()[:12] if res.returncode == 0 else f"exit {res.returncode}"
            )
        except (OSError, subprocess.TimeoutExpired) as e:
            out[tool] = f"not available ({type(e).__name__})"
    if dev.type == "npu":
        out["ok"] = (
            out["ok"] and bool(rep.get("npu", {}).get("version")) and bool(rep.get("cann", {}).get("version"))
        )
    return out


# ---- the 2-process check ----------------------------------------------------------------------------------
def _collective_device(dev) -> tuple[str, str]:
    """``(device spec for the 2 ranks, note)``: the device type when 2 are visible, else the CPU."""
    import torch

    if dev.type == "cpu":
        return "cpu", "gloo on the CPU"
    count = torch.cuda.device_count() if dev.type == "cuda" else int(torch.npu.device_count())
    if count >= 2:
        return dev.type, f"2 of {count} {dev.type} devices"
    return "cpu", f"only {count} {dev.type} device visible: the 2-rank check ran on the CPU (gloo)"


def check_collectives(dev, args) -> dict:
    import socket

    spec, note = _collective_device(dev)
    with tempfile.TemporaryDirectory(prefix="geosem_doctor_") as tmp:
        with socket.socket() as sk:
            sk.bind(("127.0.0.1", 0))
            port = sk.getsockname()[1]
        env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        for k in ("ACCELERATE_USE_DEEPSPEED", "ACCELERATE_USE_CPU"):
            env.pop(k, None)
        if spec == "cpu":
            env["ACCELERATE_USE_CPU"] = "1"
        from geosem.data.synth.generate import generate

        generate(
            "tiny", Path(tmp) / "data_cache" / "synth_tiny", seed=0, progress=False
        )  # the tiny config's data
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_addr",
            "127.0.0.1",
            "--master_port",
            str(port),
            "-m",
            "geosem.doctor",
            "--worker",
            tmp,
            "--device",
            spec,
        ]
        t0 = time.time()
        try:
            res = subprocess.run(
                cmd, env=env, capture_output=True, text=True, timeout=args.timeout_s, cwd=tmp
            )
        except subprocess.TimeoutExpired:
            return {
                "ok": False,
                "error": f"the 2-process check did not finish in {args.timeout_s} s",
                "note": note,
            }
        ranks = []
        for r in range(2):
            f = Path(tmp) / f"rank{r}.json"
            ranks.append(json.loads(f.read_text()) if f.is_file() else {"ok": False, "error": "no report"})
        ok = res.returncode == 0 and all(r.get("ok") for r in ranks)
        out = {"ok": ok, "note": note, "device": spec, "seconds": round(time.time() - t0, 1), "ranks": ranks}
        if not ok:
            out["output_tail"] = res.stdout[-2000:] + res.stderr[-4000:]
        return out


def worker(out_dir: str, device: str) -> int:
    """One rank of the 2-process check (under torch.distributed.run)."""
    import torch
    import torch.distributed as dist

    from geosem.train.build import bind_run_device, process_state

    rank = int(os.environ["RANK"])
    res: dict[str, Any] = {"rank": rank}
    try:
        from omegaconf import OmegaConf

        dev = bind_run_device(OmegaConf.create({"run": {"device": device}}))
        state = process_state(dev)
        res["world"], res["backend"] = state.num_processes, dist.get_backend()
        d = state.device
        t = torch.tensor([float(rank + 1)], device=d)
        dist.all_reduce(t)
        res["all_reduce"] = {"ok": float(t.item()) == 3.0}
        got = [None, None]
        dist.all_gather_object(got, {"rank": rank, "host": os.uname().nodename})
        gathered = [None, None] if rank == 0 else None
        dist.gather_object({"rank": rank}, gathered, dst=0)
        res["gather_object"] = {
            "ok": [g["rank"] for g in got] == [0, 1]
            and (rank != 0 or [g["rank"] for g in gathered] == [0, 1])
        }
        dist.barrier()
        res["barrier"] = {"ok": True}
        res["batchnorm_all_reduce"] = _bn_two_ranks(rank, d)
        res["train_2_steps"] = _train_two_steps(out_dir, device)
    except Exception as e:  # noqa: BLE001 (reported in the JSON)
        res["error"] = f"{type(e).__name__}: {e}"
        res["traceback"] = traceback.format_exc()[-3000:]
    res["ok"] = "error" not in res and _all_ok(res)
    (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(res, indent=1, default=str))
    return 0 if res["ok"] else 1


def _bn_two_ranks(rank: int, d) -> dict:
    """GlobalBatchNorm2d on this rank's half of a batch == one process on the whole batch."""
    import torch

    from geosem.models.batchnorm import GlobalBatchNorm2d

    x = torch.randn(4, 6, 5, 7, generator=torch.Generator().manual_seed(12)) * 2 + 1
    up = torch.randn(4, 6, 5, 7, generator=torch.Generator().manual_seed(13))
    part = slice(2 * rank, 2 * rank + 2)
    ref = torch.nn.BatchNorm2d(6).train()  # one process, the whole batch
    xr = x.clone().requires_grad_(True)
    y_full = ref(xr)
    (y_full * up).sum().backward()
    m = GlobalBatchNorm2d(6).to(d).train()  # this rank's half, statistics all-reduced
    xp = x[part].to(d).requires_grad_(True)
    y = m(xp)
    (y * up[part].to(d)).sum().backward()
    ok_y, e_y = _close(y, y_full[part], rtol=1e-4)
    ok_g, e_g = _close(xp.grad, xr.grad[part], rtol=1e-4)
    ok_m, e_m = _close(m.running_mean, ref.running_mean, rtol=1e-5)
    return {"ok": ok_y and ok_g and ok_m, "forward_err": e_y, "grad_input_err": e_g, "running_mean_err": e_m}


def _train_two_steps(out_dir: str, device: str) -> dict:
    """2 steps of the ``tiny`` config through ``geosem train`` (synthetic data, generated once)."""
    from geosem.config import load_config
    from geosem.train.cli_train import train_main

    run_dir = Path(out_dir) / "train"
    cfg = load_config(
        "tiny",
        [
            f"run.device={device}",
            "train.max_steps=2",
            "train.val_every=-1",
            "train.progress=false",
            "data.num_workers=0",
            "train.ckpt_every=2",
        ],
    )
    code = train_main(cfg, run_dir, None)
    engine = json.loads((run_dir / "engine.json").read_text()) if (run_dir / "engine.json").is_file() else {}
    ok = code == 0 and (run_dir / "checkpoints" / "step_00000002" / "model.safetensors").is_file()
    return {"ok": ok and engine.get("processes") == 2, "exit": code, "engine": engine.get("text", "")}


# ---- the whole check ------------------------------------------------------------------------------------
def doctor(args) -> dict:
    import torch

    from devices import bind_device, describe_choice

    dev = bind_device(args.device)
    report: dict[str, Any] = {
        "device": str(dev.device),
        "choice": describe_choice(dev),
        "small": bool(args.small),
        "env": {
            k: os.environ.get(k) for k in ("TORCH_NPU_FALLBACK_CPU_DISABLE", "TORCH_DEVICE_BACKEND_AUTOLOAD")
        },
        "checks": {},
    }
    s = shapes(args.small)
    report["shapes"] = s
    checks = [
        ("versions", lambda: versions(dev)),
        ("grid_sample", lambda: check_grid_sample(dev.device, s)),
        ("ransac_int64", lambda: check_ransac_int64(dev.device, s)),
        ("topk_ties", lambda: check_topk_ties(dev.device, s)),
        ("deformable_attention", lambda: check_deformable(dev.device, s)),
        ("batchnorm", lambda: check_batchnorm(dev.device, s)),
        ("fp32_islands", lambda: check_fp32_islands(dev.device, args)),
    ]
    if not args.no_collectives:
        checks.append(("collectives", lambda: check_collectives(dev, args)))
    for name, fn in checks:
        t0 = time.time()
        try:
            res = fn()
        except Exception as e:  # noqa: BLE001 (an op that fails on the device is a finding, not a crash)
            res = {
                "ok": False,
                "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc()[-3000:],
            }
        if "ok" not in res:
            res = {"ok": _all_ok(res), **res}
        res["seconds"] = round(time.time() - t0, 2)
        report["checks"][name] = res
        print(
            f"{'ok  ' if res['ok'] else 'FAIL'} {name} ({res['seconds']} s)"
            + ("" if res["ok"] else f": {_failures(res)}"),
            flush=True,
        )
    if dev.type != "cpu":
        torch_sync = getattr(torch, dev.type, None)
        if torch_sync is not None and hasattr(torch_sync, "synchronize"):
            torch_sync.synchronize()
    report["ok"] = all(c["ok"] for c in report["checks"].values())
    return report


def _failures(res: dict) -> str:
    if "error" in res:
        return str(res["error"])
    bad = [k for k, v in res.items() if isinstance(v, dict) and v.get("ok") is False]
    return ", ".join(bad) or "see the report"


def run(args) -> int:
    # before torch-npu is imported: an op without an NPU kernel must fail, not fall back to the CPU
    os.environ["TORCH_NPU_FALLBACK_CPU_DISABLE"] = "1"
    if getattr(args, "worker", None):
        return worker(args.worker, args.device)
    report = doctor(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1, default=str))
    print(f"{'all checks passed' if report['ok'] else 'FAILED'} on {report['device']}; report: {out}")
    return 0 if report["ok"] else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m geosem.doctor", description=HELP)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

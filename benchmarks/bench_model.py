"""FG^2-family and DenseFlow forward / backward time and memory per stage, and peak RSS, as a table.

    python benchmarks/bench_model.py                      # every case, batch 1 at paper size
    python benchmarks/bench_model.py --case paper_dagger --batch 3 --repeats 2
    python benchmarks/bench_model.py --case cpu --threads 1 --precision bf16
    python benchmarks/bench_model.py --case paper_denseflow,paper_gs_denseflow --set model.grid.n=32

Cases (each in its own process so that its peak RSS is its own):

- ``cpu`` / ``cpu_dagger``: ``configs/synth_gs_fg2.yaml`` / ``synth_fg2_dagger.yaml`` (trainable
  cnn_small, 21x21x11 grid, FG^2 projector at CPU widths) on 64x128 panoramas and 128x128 tiles,
  batch 8.
- ``cpu_viewbridge`` / ``cpu_gs_viewbridge``: ``synth_viewbridge.yaml`` / ``synth_gs_viewbridge.yaml``
  (the same CPU sizes; ViewBridge with one 64-wide cross-attention block).
- ``paper_viewbridge`` / ``paper_gs_viewbridge``: ``vigor_cross_unknown_viewbridge.yaml`` /
  ``vigor_cross_unknown_gs_viewbridge.yaml`` at the paper dimensions below: ViewBridge (a
  reconstruction, not ViewBridge's code: FG^2's six 1024-wide deformable cross-attention blocks,
  the Surface Model, six planar blocks) and GS-ViewBridge (single sampling with ``w = v ell``,
  six planar blocks); both with the SimRefiner and the adaptive dustbin (stage ``SimRefiner +
  adaptive dustbin``) and the mass- / visibility-gated planar blocks.
- ``paper`` / ``paper_dagger``: ``configs/vigor_cross_unknown_gs_fg2.yaml`` /
  ``vigor_cross_unknown_fg2_dagger.yaml`` dimensions: 1024 channels, 41x41x11 grid, ground map
  51x102 (714x1428 input), satellite 45x45 (630), FG^2's descriptor projection, 1024
  correspondences, the full RANSAC protocol; GS-FG^2 with six 1024-wide planar blocks and 64
  radial bins, FG^2-dagger with FG^2's six cross-attention blocks. ViT-L/14 weights cannot be
  loaded here, so the downstream stages read a random 1024-channel map, and the ``encoder`` row
  times a random **2-block** 1024-wide DINOv2 stand-in (``--vitl`` builds a random 24-block
  ViT-L/14 instead: same cost as the real one, minutes per image on a CPU).
- ``paper_denseflow`` / ``paper_gs_denseflow``: ``vigor_cross_unknown_{denseflow,gs_denseflow}.yaml``
  (ResNet18 to a stride-1 layer3, 320x640 panorama, 512x512 tile, 64x64 BEV (x 11 heights for
  GS-DenseFlow), 6-block feature / context networks, 4-level radius-4 correlation, 12 separable-GRU
  updates); ``cpu_denseflow`` / ``cpu_gs_denseflow``: ``synth_{denseflow,gs_denseflow}.yaml``,
  batch 8. Stages: encoders, (radial head), ground BEV, satellite resize, feature + context
  networks, correlation pyramid, the GRU updates, (semantic head), losses, solvers, a full step.

``--set key=value ...`` overrides the case's config (a reduced paper size on a CPU, e.g.
``data.grd_size=[160,320] data.sat_size=[256,256] model.grid.n=32``).

The ``saved MB`` column is what a stage keeps for its backward pass (the unique storages that
autograd saves during one forward; chunks recomputed in backward are not kept), the part of
its memory that grows with the batch. Each stage runs on detached copies of its inputs, so its
backward row is its own. ``matching``
is the dual-softmax (``geosem.matching`` via ``match_context``), ``losses`` the full objective
(every GS term, random targets), ``solver`` the pose prediction without / with RANSAC. The
encoder runs in FP32 by default (``--precision bf16`` for the feature region as trained: CPUs
without BF16 matrix units take a slow path, about 10x slower here).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _timed(fn, repeats: int):
    """``(median seconds, last output)`` over ``repeats`` runs after one warm-up run."""
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2], out


def _detach(x, grad: bool = True):
    """Detached copies that start a new graph (``grad=False``: as a frozen encoder's outputs)."""
    import torch

    if torch.is_tensor(x):
        return x.detach().requires_grad_(grad and x.is_floating_point())
    if isinstance(x, dict):
        return {k: _detach(v, grad) for k, v in x.items()}
    if isinstance(x, list):
        return [_detach(v, grad) for v in x]
    return x


def _leaves(out):
    import torch

    if torch.is_tensor(out):
        return [out]
    items = out.values() if isinstance(out, dict) else out if isinstance(out, (list, tuple)) else []
    return [t for v in items for t in _leaves(v)]


def _scalar(out):
    """A random linear functional of every floating tensor in ``out`` (for a backward pass)."""
    total = None
    for v in _leaves(out):
        if v.is_floating_point() and v.requires_grad:
            term = (v * torch_randn_like(v)).sum()
            total = term if total is None else total + term
    return total


def torch_randn_like(v):
    import torch

    return torch.randn_like(v)


def _saved_mb(fn) -> float:
    """MB of the unique storages autograd saves for backward during one ``fn()``."""
    import torch

    seen: dict[int, int] = {}

    def pack(t):
        try:
            st = t.untyped_storage()
            seen[st.data_ptr()] = st.nbytes()
        except (RuntimeError, NotImplementedError):
            pass
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return sum(seen.values()) / 2**20


def _stage(name, fn, repeats, results, backward=True):
    """Median forward time of ``fn()`` and, when it has a graph, of the backward pass alone."""
    fwd, out = _timed(fn, repeats)
    saved = _saved_mb(fn) if backward else None
    bwd = None
    if backward and _scalar(out) is not None:
        times = []
        for _ in range(repeats + 1):
            loss = _scalar(fn())
            t0 = time.perf_counter()
            loss.backward()
            times.append(time.perf_counter() - t0)
        bwd = sorted(times[1:])[len(times[1:]) // 2]
    results.append((name, fwd, bwd, saved))
    return out


CASES = {"cpu": "synth_gs_fg2", "cpu_dagger": "synth_fg2_dagger", "paper": "vigor_cross_unknown_gs_fg2",
         "paper_dagger": "vigor_cross_unknown_fg2_dagger", "cpu_viewbridge": "synth_viewbridge",
         "cpu_gs_viewbridge": "synth_gs_viewbridge", "paper_viewbridge": "vigor_cross_unknown_viewbridge",
         "paper_gs_viewbridge": "vigor_cross_unknown_gs_viewbridge", "cpu_denseflow": "synth_denseflow",
         "cpu_gs_denseflow": "synth_gs_denseflow", "paper_denseflow": "vigor_cross_unknown_denseflow",
         "paper_gs_denseflow": "vigor_cross_unknown_gs_denseflow"}


def _build(case: str, vitl: bool, precision: str, extra: list[str] | None = None):
    from geosem.config import load_config
    from geosem.models.build import build_model

    path = CASES[case]  # a config name (load_config finds it)
    extra = list(extra or [])
    if case.startswith("cpu") or "denseflow" in case:
        init = ["model.denseflow.init=random"] if "denseflow" in case else []  # timings: no weights file
        cfg = load_config(path, [f"train.mixed_precision={precision}", *init, *extra])
        return cfg, build_model(cfg).train()
    layers, blocks = (24, "[11, 23]") if vitl else (2, "[0, 1]")
    hf = (f"{{hidden_size: 1024, num_hidden_layers: {layers}, num_attention_heads: 16, "
          "intermediate_size: 4096, patch_size: 14, image_size: 518}")
    over = [f"model.encoder.hf_config={hf}", f"model.encoder.radial_blocks={blocks}",
            f"train.mixed_precision={precision}", *extra]
    cfg = load_config(path, over)
    return cfg, build_model(cfg).train()


def run_case(case: str, batch_size: int, repeats: int, vitl: bool, precision: str = "no",
             extra: list[str] | None = None) -> dict:
    import torch

    from geosem.losses.objective import objective
    from geosem.models.testing import random_batch, random_targets
    from geosem.pose.predict import match_context, predict_pose

    if "denseflow" in case:
        return run_denseflow_case(case, batch_size, repeats, precision, extra)
    torch.manual_seed(0)
    cfg, model = _build(case, vitl, precision, extra)
    grd_hw, sat_hw = tuple(cfg.data.grd_size), tuple(cfg.data.sat_size)
    b = batch_size or (8 if case.startswith("cpu") else 1)
    batch = random_targets(random_batch(b, grd_hw, sat_hw), grd_hw, sat_hw)
    batch["sat_mpp"] = torch.full((b,), 0.114 * 640 / sat_hw[0])
    res: list = []
    def encode():
        return [model.encode(batch["grd"]), model.encode(batch["sat"], False)]

    enc = _stage("encoder (grd + sat)", encode, repeats, res)
    fg, fs = _detach(enc[0], model.encoder.trainable), _detach(enc[1], model.encoder.trainable)
    hw = tuple(fg["appearance"].shape[-2:])
    r = None
    if model.radial is not None:
        r = _stage("radial head", lambda: model.radial(fg["radial_feats"], wrap=True), repeats, res)
        r = _detach(r)

    vb = getattr(model, "variant", "")  # viewbridge | gs_viewbridge | "" (fg2)

    def lifting():
        lg = model.lifter.grid_for(batch, hw, b)
        ell = model.likelihood(r, lg)["likelihood"] if r is not None else None
        if vb == "gs_viewbridge":
            v, w = model.lifting.aggregator.parts(model.lifter, fg["appearance"], lg, ell)
            return [model.lifter.weighted_sum(fg["appearance"], lg, w), w]
        return list(model.lifting(model.lifter, fg["appearance"], lg, ell))

    cross = model.lifting.has_context
    name = {"viewbridge": "lifting: ViewBridge cross-attn", "gs_viewbridge": "lifting (w = v ell)"}.get(
        vb, "lifting: FG2 cross-attn blocks" if cross else "lifting + aggregation")
    bev, w = _detach(_stage(name, lifting, repeats, res))
    valid = torch.ones(b, model.grid.n, model.grid.n, dtype=torch.bool)
    extra, gate = {}, None
    if vb == "viewbridge":
        extra = _detach(_stage("Surface Model (visibility)", lambda: model.surface(w, valid), repeats, res))
        gate = extra["visibility_grd"]
    elif vb == "gs_viewbridge":
        gate = w.sum(-1)
        extra = {"mass_grd": gate}
    ground = model.ground if cross else model.ground.proj
    if not cross:
        label = "planar blocks" + (" (gated)" if gate is not None else "")
        x = _detach(_stage(label, lambda: _planar(model.ground, bev, gate), repeats, res))
    else:
        x = bev
    proj = model.cfg.model.projector
    desc_grd = _detach(_stage(f"ground projector ({proj})", lambda: ground(x), repeats, res))
    desc_sat = _detach(_stage(f"satellite branch ({model.cfg.model.projector})",
                              lambda: model.sat(fs["appearance"]), repeats, res))
    if model.semantic is not None:  # FG^2-dagger has no semantic head
        sem = _stage("semantic head (both)", lambda: [model.semantic(desc_grd), model.semantic(desc_sat)],
                     repeats, res)
        sem_pred = {"sem_logits_grd": _detach(sem[0]), "sem_logits_sat": _detach(sem[1])}
    else:
        sem_pred = {}
    pred = {"desc_grd": desc_grd, "desc_sat": desc_sat, "weights": w, "likelihood": w,
            **sem_pred,
            "valid_grd": torch.ones(b, model.grid.n, model.grid.n, dtype=torch.bool),
            "valid_sat": torch.ones(b, model.grid.n, model.grid.n, dtype=torch.bool),
            "dustbin": model.dustbin.detach().clone().requires_grad_(True),
            **({k: _detach(r[k]) for k in ("surface_logit", "radial_logits", "depth_mean", "depth_std")}
               if r is not None else {})}
    if vb:
        from geosem.matching import match_scores

        def back_end():
            raw = match_scores(desc_sat.flatten(2), desc_grd.flatten(2), model.temperature)
            flat = valid.flatten(1)
            return [model.refiner(raw, flat, flat), model.dustbin_head(desc_sat, pred["dustbin"]),
                    model.dustbin_head(desc_grd, pred["dustbin"])]

        logits, db_s, db_g = _detach(_stage("SimRefiner + adaptive dustbin", back_end, repeats, res))
        pred.update(match_logits=logits, dustbin_sat=db_s, dustbin_grd=db_g, height_weights=w,
                    **({"mass_grd": extra["mass_grd"]} if "mass_grd" in extra else {}))
    _stage("matching (dual softmax)", lambda: [match_context(pred, batch, cfg).P], repeats, res)
    _stage("losses (full objective)", lambda: objective(pred, batch, cfg)["total"], repeats, res)
    gen = torch.Generator().manual_seed(0)
    _stage("solver: Procrustes", lambda: predict_pose(pred, batch, cfg, False, gen), repeats, res, False)
    few = max(1, repeats // 2)
    _stage("solver: RANSAC", lambda: predict_pose(pred, batch, cfg, True, gen), few, res, False)

    def step():
        p = model(batch)
        model.loss(p, batch)["total"].backward()

    _stage("full training step", step, few, res, False)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    trainable = sum(p.numel() for n, p in model.named_parameters() if p.requires_grad)
    return {"case": case, "config": CASES[case], "trainable_params": trainable, "batch": b,
            "grd": list(grd_hw), "sat": list(sat_hw), "feat": list(hw),
            "grid": [model.grid.n, model.grid.n, model.grid.n_z], "channels": model.encoder.out_channels,
            "encoder": type(model.encoder).__name__ + ("" if case.startswith("cpu") else
                                                       f" ({'24' if vitl else '2'}-block random stand-in)"),
            "stages": res, "peak_rss_mb": rss, "threads": torch.get_num_threads(), "precision": precision}


def run_denseflow_case(case: str, batch_size: int, repeats: int, precision: str,
                       extra: list[str] | None) -> dict:
    """The DenseFlow / GS-DenseFlow stages (``geosem/models/denseflow.py``), each on detached inputs."""
    import torch
    import torch.nn.functional as F

    from geosem.models.denseflow import convex_upsample, correlation_pyramid, identity_coords, lookup
    from geosem.models.testing import random_batch, random_targets

    torch.manual_seed(0)
    cfg, model = _build(case, False, precision, extra)
    df, n = model.df, model.grid.n
    grd_hw, sat_hw = tuple(cfg.data.grd_size), tuple(cfg.data.sat_size)
    b = batch_size or (8 if case.startswith("cpu") else 1)
    batch = random_targets(random_batch(b, grd_hw, sat_hw), grd_hw, sat_hw)
    batch["sat_mpp"] = torch.full((b,), 0.114 * 640 / sat_hw[0])
    res: list = []
    enc = _stage("encoders (ResNet18 grd + sat)", lambda: [model.encode(model.enc_grd, batch["grd"]),
                                                            model.encode(model.enc_sat, batch["sat"])],
                 repeats, res)
    f_grd, f_sat = _detach(enc[0]), _detach(enc[1])
    if model.geosem:
        bev = _detach(_stage("GS lifting: radial + vertical, w = j/sum j",
                             lambda: model.geosem_bev(f_grd, batch)[0], repeats, res))
    else:
        bev = _detach(_stage("ground BEV (fixed camera height)", lambda: model.ground_bev(f_grd, batch)[0],
                             repeats, res))
    sat = _detach(_stage("satellite resize to n x n", lambda: F.interpolate(
        f_sat, size=(n, n), mode="bilinear", align_corners=False), repeats, res))
    nets = _stage("feature + context networks", lambda: [model.fnet(bev), model.fnet(sat), model.cnet(bev)],
                  repeats, res)
    fg, fs, cn = (_detach(t) for t in nets)
    pyr = _stage("correlation pyramid", lambda: correlation_pyramid(fg, fs, int(df.corr_levels)),
                 repeats, res)
    pyr = [_detach(p) for p in pyr]

    def updates():
        h, ctx = torch.split(cn, [int(df.hidden_dim), int(df.context_dim)], 1)
        h, ctx = torch.tanh(h), F.relu(ctx)
        base = identity_coords(b, n, bev.device)
        flow, out = torch.zeros_like(base), []
        for _ in range(int(df.iters)):
            corr = lookup(pyr, (base + flow).detach(), int(df.corr_radius))
            h, delta, conf, mask = model.update(h, ctx, corr, flow.detach())
            flow = flow.detach() + delta
            out += [flow, conf] + ([] if mask is None else [convex_upsample(flow, mask, model.up)])
        return out

    _stage(f"{int(df.iters)} GRU updates (lookup + update + {model.up}x convex upsampling)", updates,
           repeats, res)
    if model.geosem:
        _stage("semantic head (both)", lambda: [model.semantic(fg), model.semantic(fs)], repeats, res)
    pred = _detach(model(batch))
    _stage("losses (full objective)", lambda: model.loss(pred, batch)["total"], repeats, res)
    gen = torch.Generator().manual_seed(0)
    _stage("solver: Procrustes", lambda: model.predict_pose(pred, batch, False, gen), repeats, res, False)
    few = max(1, repeats // 2)
    _stage("solver: RANSAC", lambda: model.predict_pose(pred, batch, True, gen), few, res, False)

    def step():
        p = model(batch)
        model.loss(p, batch)["total"].backward()

    _stage("full training step", step, few, res, False)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return {"case": case, "config": CASES[case], "trainable_params": trainable, "batch": b,
            "grd": list(grd_hw), "sat": list(sat_hw), "feat": list(f_grd.shape[-2:]),
            "grid": [n, n, model.grid.n_z if model.geosem else 1], "channels": model.enc_grd.out_channels,
            "encoder": "ResNet18 x 2 (random init)", "stages": res, "peak_rss_mb": rss,
            "threads": torch.get_num_threads(), "precision": precision}


def _planar(branch, bev, gate=None):
    """The planar part of a ``GroundBranch`` (input projection, blocks, LayerNorm, and the
    ViewBridge gate ``[B, n, n]`` before and after them, as ``GroundBranch.forward``): ``[B, dim, n, n]``."""
    b, _, n, _ = bev.shape
    g = None if gate is None else gate.reshape(b, n * n, 1)
    x = branch.inp(bev.flatten(2).transpose(1, 2)) + branch.pos
    x = x if g is None else x * g
    for block in branch.blocks:
        x = block(x)
    x = branch.norm(x) if g is None else branch.norm(x) * g
    return x.transpose(1, 2).reshape(b, -1, n, n)


def _print(r: dict) -> None:
    print(f"\n== {r['case']} ({r['config']}, {r['trainable_params'] / 1e6:.2f} M trainable): "
          f"batch {r['batch']}, "
          f"grd {r['grd']} -> feat {r['feat']}, sat {r['sat']}, "
          f"grid {'x'.join(map(str, r['grid']))}, {r['channels']} ch, {r['encoder']}, "
          f"{r['threads']} threads, encoder precision {r['precision']}")
    print(f"{'stage':34s} {'forward s':>10s} {'backward s':>11s} {'saved MB':>9s}")
    for name, fwd, bwd, saved in r["stages"]:
        print(f"{name:34s} {fwd:10.4f} {'-' if bwd is None else f'{bwd:.4f}':>11s} "
              f"{'-' if saved is None else f'{saved:.0f}':>9s}")
    print(f"peak RSS: {r['peak_rss_mb']:.0f} MB")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="all", help=f"comma-separated: {', '.join(CASES)}, or all")
    ap.add_argument("--batch", type=int, default=0, help="batch size (0: 8 for cpu*, 1 for paper*)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median)")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch default)")
    ap.add_argument("--vitl", action="store_true", help="paper case: random 24-block ViT-L/14 encoder")
    ap.add_argument("--precision", choices=["no", "bf16"], default="no",
                    help="train.mixed_precision for the encoder (default no: CPU BF16 matmuls are slow)")
    ap.add_argument("--set", nargs="*", default=[], metavar="key=value",
                    help="config overrides of every case (e.g. a reduced paper size on a CPU)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        import torch

        if args.threads:
            torch.set_num_threads(args.threads)
        res = run_case(args.case, args.batch, args.repeats, args.vitl, args.precision, args.set)
        print("RESULT " + json.dumps(res), flush=True)
        return 0
    cases = list(CASES) if args.case == "all" else args.case.split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case(s) {unknown}; known: {', '.join(CASES)}, all")
    for case in cases:
        cmd = [sys.executable, __file__, "--child", "--case", case, "--batch", str(args.batch),
               "--repeats", str(args.repeats), "--threads", str(args.threads), "--precision", args.precision]
        cmd += ["--vitl"] if args.vitl else []
        cmd += ["--set", *args.set] if args.set else []
        out = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
        if out.returncode or not lines:
            print(out.stdout[-2000:] + out.stderr[-4000:], file=sys.stderr)
            return out.returncode or 1
        _print(json.loads(lines[-1][7:]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""One prepared device check (issue 15): what bounds a paper-config training step on one device.

    benchmarks/device_check.sh                                    # CUDA GPU / Ascend NPU / CPU (auto)
    python benchmarks/device_check.py --device npu:0 --config vigor_cross_unknown_fg2_dagger
    python benchmarks/device_check.py --small                    # CPU-sized shapes (the test suite)

Prints a summary and writes JSON (``--out``, default ``runs/device_check/device_check.json``):

- ``encoder``: encoder-only forward (both views, BF16 feature region, no grad) per sample;
  without ``--encoder-path`` a randomly initialised ViT-L/14 of DINOv2's shape
  (``transformers.Dinov2Config``, built offline) costs what the real one does.
- ``batch_probe``: the training step at ``train.global_batch`` (24) on this one device, then
  doubled while it fits or halved until it fits (out-of-memory errors caught, device-agnostic):
  the largest per-device batch tried that fits and whether 24 fits.
- ``step``: the full training step (forward, objective, backward, Adam step) at that batch,
  per sample, its peak device memory and the headline ``step / encoder`` ratio.
- ``stages``: one more step with the device synchronised around each stage (exclusive times:
  encoder, radial head, lifting + aggregation, planar blocks, satellite branch, semantic head,
  matching, losses, backward, optimizer).
- ``loader``: training-loader samples/s (``data.root``, or a generated synthetic set at the
  config's image sizes) against the step's demand (samples/s of the step).
- ``eval``: forward + pose solving samples/s at ``eval.batch_size``, RANSAC off and on, and
  the projected hours for the VIGOR cross-area test split (53,694 samples) on one device.

Sections that would overrun ``--budget-s`` (300 s including warm-up) are skipped and say so.
``--small`` swaps in tiny shapes (a 32-wide 24-block DINOv2, 70x140 panoramas, a 9x9x3 grid,
a reduced RANSAC) so that the whole check runs on a CPU in seconds; the code path is the same.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VITL14 = dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
              patch_size=14, image_size=518)  # DINOv2 ViT-L/14
SMALL_DINOV2 = dict(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                    patch_size=14, image_size=518)
VIGOR_CROSS_TEST = 53694
SMALL = ["model.encoder.channels=32", "model.encoder.radial_blocks=[1,3]", "data.num_workers=0",
         "data.grd_size=[70,140]", "data.sat_size=[42,42]", "model.grid.n=9", "model.grid.n_z=3",
         "model.planar_blocks=1", "model.planar_dim=32", "model.planar_heads=2", "model.descriptor_dim=16",
         "model.radial_bins=8", "model.radial_hidden=16", "model.vertical_hidden=8", "model.sat_hidden=16",
         "model.semantic_hidden=8", "model.num_correspondences=64", "eval.ransac_rounds=2",
         "eval.ransac_matches=256", "eval.ransac_hypotheses=20", "eval.batch_size=2", "train.global_batch=2"]


def _hf(conf: dict) -> str:
    return "model.encoder.hf_config={" + ", ".join(f"{k}: {v}" for k, v in conf.items()) + "}"


def build(args):
    """``(cfg, model, device)`` for the check: the config's model, a random ViT unless weights are given."""
    import torch

    from devices import resolve_device
    from geosem.config import load_config
    from geosem.train.build import build_model

    dev = resolve_device(args.device).device
    over = ["model.encoder.name=dinov2", f"run.device={dev.type}"]
    if args.encoder_path:
        over.append(f"model.encoder.path={args.encoder_path}")
    else:
        over.append(_hf(SMALL_DINOV2 if args.small else VITL14))
    if args.small:
        over += SMALL
    cfg = load_config(args.config, over + list(args.overrides))
    torch.manual_seed(0)
    model = build_model(cfg).to(dev).train()
    return cfg, model, dev


def make_batch(cfg, b: int, device, seed: int = 0) -> dict:
    """A random training batch with every target at the config's image sizes, on ``device``."""
    import torch

    from geosem.models.testing import random_batch, random_targets

    grd, sat = tuple(cfg.data.grd_size), tuple(cfg.data.sat_size)
    batch = random_targets(random_batch(b, grd, sat, seed=seed), grd, sat, seed)
    batch["sat_mpp"] = torch.full((b,), 0.113248 * 640 / sat[0])
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


class Timer:
    """Median wall time of a callable with the device synchronised before and after each run."""

    def __init__(self, device, repeats: int = 3):
        from devices import synchronize

        self.sync = lambda: synchronize(device)
        self.repeats = repeats

    def __call__(self, fn, warmup: int = 1, repeats: int = 3) -> float:
        repeats = min(repeats, self.repeats)
        for _ in range(warmup):
            fn()
        times = []
        for _ in range(repeats):
            self.sync()
            t0 = time.perf_counter()
            fn()
            self.sync()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)


def encoder_forward(model, batch):
    import torch

    with torch.no_grad():
        model.encode(batch["grd"], with_radial=model.radial is not None)
        model.encode(batch["sat"], with_radial=False)


def train_step(model, optimizer, batch, stages=None):
    """One optimizer step: forward, objective (FP32 region), backward, Adam; ``stages`` times them."""
    from devices import fp32_region

    stage = stages.stage if stages is not None else _no_stage
    pred = model(batch)
    with fp32_region(pred, device=batch["grd"].device) as pred32:
        losses = model.loss(pred32, batch)
    with stage("backward"):
        losses["total"].backward()
    with stage("optimizer"):
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)


class _Null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _no_stage(name):
    return _Null()


class StageTimes:
    """Exclusive wall time per named stage, the device synchronised at every boundary.

    Stages nest (``lifting`` contains the radial head): a stage's time excludes its children.
    :meth:`instrument` wraps the model's parts (module forwards, ``ground_bev``) and the matching
    / objective functions; parts a model does not have are skipped, so a new back end still runs.
    """

    MODULES = {"encoder": "encoder", "radial": "radial head", "ground": "planar blocks + projector",
               "sat": "satellite branch", "semantic": "semantic head"}

    def __init__(self, device):
        from devices import synchronize

        self.sync = lambda: synchronize(device)
        self.totals: dict[str, float] = {}
        self.stack: list[list] = []
        self.undo: list = []

    def stage(self, name):
        timer = self

        class _Ctx:
            def __enter__(self):
                timer.sync()
                timer.stack.append([name, time.perf_counter(), 0.0])
                return self

            def __exit__(self, *exc):
                timer.sync()
                n, t0, child = timer.stack.pop()
                dt = time.perf_counter() - t0
                timer.totals[n] = timer.totals.get(n, 0.0) + dt - child
                if timer.stack:
                    timer.stack[-1][2] += dt
                return False

        return _Ctx()

    def _wrap(self, owner, attr: str, name: str) -> None:
        fn = getattr(owner, attr, None)
        if fn is None:
            return
        inst = owner.__dict__.get(attr) if hasattr(owner, "__dict__") else None

        def wrapped(*a, **k):
            with self.stage(name):
                return fn(*a, **k)

        setattr(owner, attr, wrapped)
        self.undo.append((owner, attr, inst))

    def instrument(self, model) -> StageTimes:
        import geosem.losses.objective as objective_mod

        for attr, name in self.MODULES.items():
            mod = getattr(model, attr, None)
            if mod is not None:
                self._wrap(mod, "forward", name)
        self._wrap(model, "ground_bev", "lifting + aggregation")
        self._wrap(model, "loss", "losses")
        self._wrap(objective_mod, "match_context", "matching (dual softmax)")
        return self

    def remove(self) -> None:
        for owner, attr, inst in reversed(self.undo):
            if inst is None:
                delattr(owner, attr)
            else:
                setattr(owner, attr, inst)
        self.undo.clear()


def try_batch(model, optimizer, cfg, device, b: int, timer: Timer):
    """Seconds per step at batch ``b`` (one warm-up, two timed), or ``None`` when it runs out of memory."""
    from devices import empty_cache, is_out_of_memory

    batch = None
    try:
        batch = make_batch(cfg, b, device)
        return timer(lambda: train_step(model, optimizer, batch), warmup=1, repeats=2)
    except Exception as exc:  # noqa: BLE001 - only out-of-memory is expected here
        if not is_out_of_memory(exc):
            raise
        return None
    finally:
        batch = None  # noqa: F841 - frees the batch before the cache is emptied
        optimizer.zero_grad(set_to_none=True)
        empty_cache(device)


def probe_batches(model, optimizer, cfg, device, timer, start: int, limit: int, deadline: float) -> dict:
    """Double from ``start`` while the step fits (up to ``limit``), else halve until it fits."""
    tried: dict[int, float | None] = {}
    b = start
    tried[b] = try_batch(model, optimizer, cfg, device, b, timer)
    step = 2 if tried[b] is not None else 0.5
    while time.perf_counter() < deadline:
        b = int(b * step)
        if b < 1 or b > limit or b in tried:
            break
        tried[b] = try_batch(model, optimizer, cfg, device, b, timer)
        if (tried[b] is None) == (step == 2):
            break  # doubling hit the limit, or halving found a fit
    fits = [k for k, v in tried.items() if v is not None]
    return {"tried": {str(k): v for k, v in sorted(tried.items())}, "largest_fitting": max(fits, default=0),
            "start": start, "fits_start": tried[start] is not None}


def stage_breakdown(model, optimizer, batch, device) -> dict[str, float]:
    st = StageTimes(device).instrument(model)
    try:
        train_step(model, optimizer, batch, st)  # warm-up of the instrumented path
        st.totals.clear()
        t0 = time.perf_counter()
        with st.stage("other (forward glue)"):
            train_step(model, optimizer, batch, st)
        st.totals["total"] = time.perf_counter() - t0
    finally:
        st.remove()
    return st.totals


def loader_figures(cfg, args, demand: float, deadline: float) -> dict:
    """Training-loader samples/s (real data at ``data.root`` or a generated synthetic set)."""
    from omegaconf import OmegaConf

    from geosem.data.build import make_loader
    from geosem.train.build import build_dataset

    data = cfg.data
    source = "data.root"
    if not Path(str(data.root)).is_dir():
        preset = "tiny" if args.small else "bench"
        from geosem.data.synth.generate import generate
        from geosem.data.synth.presets import get_preset

        out = Path("data_cache") / f"device_check_{preset}"  # under the working directory, as data.root
        generate(preset, out, seed=0, datasets=("vigor",), progress=False)
        cities = list(get_preset(preset).vigor_cities)
        cfg = OmegaConf.merge(cfg, {"data": {"dataset": "vigor", "root": str(out / "VIGOR"),
                                             "train_cities": cities[:1], "test_cities": cities[1:]}})
        source = f"synthetic preset '{preset}' (no data at data.root={data.root})"
    ds = build_dataset(cfg, "train")
    b = max(1, int(args.loader_batch or cfg.eval.batch_size))
    workers = int(cfg.data.num_workers)
    loader = make_loader(ds, batch_size=b, shuffle=True, num_workers=workers, drop_last=False)
    n, t0, started = 0, None, time.perf_counter()
    for i, batch in enumerate(loader):
        if i == 1:
            t0 = time.perf_counter()  # the first batch pays the worker start
        elif i > 1:
            n += len(batch["sample_id"])
        if time.perf_counter() > min(deadline, started + args.loader_s) and i > 2:
            break
    rate = n / (time.perf_counter() - t0) if t0 and n else float("nan")
    return {"source": source, "workers": workers, "batch": b, "samples": n, "samples_per_s": rate,
            "step_demand_samples_per_s": demand, "loader_over_demand": rate / demand if demand else None,
            "samples_in_set": len(ds)}


def eval_figures(model, cfg, device, timer) -> dict:
    import torch

    from devices import fp32_region

    b = int(cfg.eval.batch_size)
    batch = make_batch(cfg, b, device, seed=1)
    model.eval()
    out = {"batch": b}
    try:
        for ransac in (False, True):
            gen = torch.Generator(device=device).manual_seed(0)

            def run(ransac=ransac, gen=gen):
                with torch.no_grad():
                    pred = model(batch)
                    with fp32_region(pred, device=device) as pred32:
                        model.predict_pose(pred32, batch, ransac, generator=gen)

            sec = timer(run, warmup=1, repeats=2)
            key = "ransac" if ransac else "no_ransac"
            out[key] = {"samples_per_s": b / sec,
                        "vigor_cross_test_hours": VIGOR_CROSS_TEST * sec / b / 3600}
    finally:
        model.train()
    return out


def run_check(args) -> dict:
    import torch

    from devices import memory_stats, reset_peak_memory
    from geosem.train.build import build_optimizer

    t_start = time.perf_counter()
    deadline = t_start + args.budget_s
    cfg, model, device = build(args)
    optimizer = build_optimizer(cfg, model)
    timer = Timer(device, 1 if args.small else 3)
    res: dict = {"config": args.config, "small": args.small, "device": str(device),
                 "device_name": _device_name(device), "torch": torch.__version__,
                 "threads": torch.get_num_threads(), "precision": str(cfg.train.mixed_precision),
                 "encoder_model": args.encoder_path or ("random tiny DINOv2 (32 wide, 4 blocks)" if args.small
                                                  else "random ViT-L/14 (DINOv2 shape)"),
                 "grd_size": list(cfg.data.grd_size), "sat_size": list(cfg.data.sat_size),
                 "grid": [int(cfg.model.grid.n), int(cfg.model.grid.n), int(cfg.model.grid.n_z)]}
    start = int(args.start_batch or cfg.train.global_batch)
    limit = min(args.max_batch, 2 * start) if args.small else args.max_batch
    probe = probe_batches(model, optimizer, cfg, device, timer, start, limit, deadline - 0.4 * args.budget_s)
    res["batch_probe"] = probe
    b = probe["largest_fitting"]
    if not b:
        res["error"] = "no batch size fits this device"
        return res
    batch = make_batch(cfg, b, device)
    enc = timer(lambda: encoder_forward(model, batch), warmup=1, repeats=3)
    reset_peak_memory(device)
    step = timer(lambda: train_step(model, optimizer, batch), warmup=1, repeats=3)
    mem = memory_stats(device)
    res["encoder"] = {"batch": b, "s_per_sample": enc / b, "s_per_batch": enc}
    res["step"] = {"batch": b, "s_per_sample": step / b, "s_per_step": step, "samples_per_s": b / step,
                   "peak_mem_gib": mem["peak_bytes"] / 2**30, "mem_source": mem["source"],
                   "step_over_encoder": step / enc}
    res["stages"] = stage_breakdown(model, optimizer, batch, device)
    res["main_s"] = time.perf_counter() - t_start
    batch = None  # noqa: F841
    sections = (("eval", lambda: eval_figures(model, cfg, device, timer)),
                ("loader", lambda: loader_figures(cfg, args, b / step, deadline)))
    for name, fn in sections:
        t0 = time.perf_counter()
        res[name] = fn() if t0 < deadline - 0.05 * args.budget_s else {"skipped": "time budget"}
        res[name]["section_s"] = time.perf_counter() - t0
    res["wall_s"] = time.perf_counter() - t_start
    return res


def _device_name(device) -> str:
    import platform

    import torch

    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    if device.type == "npu":
        return str(torch.npu.get_device_name(device))
    return platform.processor() or platform.machine()


def summary(r: dict) -> str:
    lines = [f"device check: {r['device']} ({r['device_name']}), torch {r['torch']}, {r['config']}"
             f"{' --small' if r['small'] else ''}, encoder {r['encoder_model']}, precision {r['precision']}"]
    p = r["batch_probe"]
    lines.append(f"batch probe (s/step): {p['tried']} -> largest fitting {p['largest_fitting']}; "
                 f"batch {p['start']} fits: {p['fits_start']}")
    if "step" not in r:
        return "\n".join(lines + [r.get("error", "")])
    s, e = r["step"], r["encoder"]
    lines.append(f"HEADLINE step / encoder-only = {s['step_over_encoder']:.2f} at batch {s['batch']}: "
                 f"step {s['s_per_sample'] * 1e3:.1f} ms/sample ({s['samples_per_s']:.2f} samples/s), "
                 f"encoder-only {e['s_per_sample'] * 1e3:.1f} ms/sample; peak memory "
                 f"{s['peak_mem_gib']:.2f} GiB ({s['mem_source']})")
    total = r["stages"].get("total", 0.0) or 1.0
    lines.append("stages (exclusive, synchronised), s per step: " + ", ".join(
        f"{k} {v:.4f} ({100 * v / total:.0f}%)" for k, v in r["stages"].items() if k != "total")
        + f"; total {total:.4f}")
    ev = r.get("eval", {})
    if "ransac" in ev:
        lines.append(f"eval (batch {ev['batch']}): {ev['no_ransac']['samples_per_s']:.2f} samples/s "
                     f"without RANSAC, {ev['ransac']['samples_per_s']:.2f} with; VIGOR cross test (53,694) "
                     f"with RANSAC {ev['ransac']['vigor_cross_test_hours']:.2f} h on this device")
    ld = r.get("loader", {})
    if "samples_per_s" in ld:
        lines.append(f"loader ({ld['source']}, {ld['workers']} workers, batch {ld['batch']}): "
                     f"{ld['samples_per_s']:.2f} samples/s vs step demand "
                     f"{ld['step_demand_samples_per_s']:.2f} "
                     f"(x{ld['loader_over_demand']:.2f})")
    lines.append(f"wall {r['wall_s']:.1f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="vigor_cross_unknown_gs_fg2",
                    help="experiment config: a shipped name (configs/) or a YAML path; its model, "
                         "sizes and batch are what is measured")
    ap.add_argument("--device", default="auto", help="auto | cuda[:i] | npu[:i] | cpu")
    ap.add_argument("--encoder-path", default="", help="local DINOv2 weights (default: random ViT-L/14)")
    ap.add_argument("--small", action="store_true", help="tiny shapes (CPU, the test suite)")
    ap.add_argument("--start-batch", type=int, default=0, help="first batch tried (0: train.global_batch)")
    ap.add_argument("--max-batch", type=int, default=48, help="largest batch the probe tries")
    ap.add_argument("--budget-s", type=float, default=300.0, help="wall-time budget, warm-up included")
    ap.add_argument("--loader-s", type=float, default=20.0, help="seconds of loader timing at most")
    ap.add_argument("--loader-batch", type=int, default=0, help="loader batch (0: eval.batch_size)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch default)")
    ap.add_argument("--out", default="runs/device_check/device_check.json")
    ap.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = ap.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    res = run_check(args)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(summary(res))
    print(f"wrote {out}")
    return 0 if "step" in res else 1


if __name__ == "__main__":
    raise SystemExit(main())

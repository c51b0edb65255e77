"""Loader throughput: samples/s per case, resized-cache mode and DataLoader worker count, and
the time of every loading stage, at demo, VIGOR and KITTI sizes.

    python benchmarks/bench_loader.py                 # generates the synthetic data it needs
    python benchmarks/bench_loader.py --cache DIR     # reuse / keep generated data in DIR
    python benchmarks/bench_loader.py --cases vigor+targets --resized off,all --workers 0 --repeats 5
    python benchmarks/bench_loader.py --vigor-root /data/VIGOR --kitti-root /data/KITTI

Cases: ``demo`` (synthetic demo-like panoramas 128x256 -> 128x256, tiles 128 -> 128),
``vigor`` (2048x1024 JPEG panorama -> 320x640, 640-px PNG tile -> 512), ``vigor+targets``
(the same with the four synthetic targets attached: ground ones stored at 1024x2048, tile
ones at 640x640), ``vigor-paper+targets`` (the paper's input sizes 714x1428 / 630x630) and
``kitti`` (375x1242 PNG -> 256x1024, 512-px tile -> 512, north-up window shift).

Every case runs once per ``--resized`` mode (``data.resized_cache``: ``off`` decodes and resizes
every sample, ``all`` reads images and targets from the resized cache, ``targets`` only the
targets). The modes alternate inside each of ``--repeats`` rounds in this one process, and the
table gives medians, so a machine loaded by other jobs slows every mode alike. One timed round
loads every sample ``--passes`` times after an untimed warm-up pass (which builds the cache).
torch and OpenCV use one thread; with 0 workers the loader runs on one core and
``samples/CPU-s`` (samples per second of this process's CPU time) is the per-core rate even
when other jobs share the core; ``sys ms`` and ``faults`` (0 workers) are the system CPU time and
the minor page faults of that process per sample (the malloc settings of
``geosem.data.io.tune_malloc``; ``GEOSEM_MALLOC_TUNING=0`` to compare).

The stage table (0 workers, CPU milliseconds of the loading thread per sample, medians):
``decode`` (read + decode + resize both
images, or read them from the cache), ``codec`` (part of ``decode`` when it decodes: the two
``cv2.imdecode`` calls alone, at the JPEG reduction the loader uses; ``1000 / codec`` bounds the
uncached-image rate on this core whatever the rest costs), ``targets`` (read + resize the needed
targets, or read them from the cache), ``augment`` (roll / tile warp and the conversion to float tensors),
``collate`` (stacking a batch, per sample) and ``build`` (a cache miss: the uncached work plus
writing the file, once per image).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

ALL_TARGETS = {"grd_depth", "grd_sem", "sat_height", "sat_sem"}


def _cfg(**kw):
    from omegaconf import OmegaConf

    from geosem.data.config import DataConfig

    return OmegaConf.merge(OmegaConf.structured(DataConfig), kw)


def _synth(cache: Path, preset: str) -> Path:
    from geosem.data.synth.generate import generate

    out = cache / preset
    t0 = time.time()
    info = generate(preset, out, seed=0, progress=False)
    if not info.get("skipped"):
        print(f"generated synthetic '{preset}' in {time.time() - t0:.1f} s -> {out}", flush=True)
    return out


def throughput(ds, workers: int, passes: int, batch: int, warm: bool = True) -> tuple[float, ...]:
    """``(samples per wall second, samples per CPU second of this process, system CPU ms per
    sample, minor page faults per sample)`` over ``passes`` timed passes (after one warm-up pass
    unless ``warm`` is False). The last two are this process's (0 workers: the loading thread's)."""
    import resource

    from geosem.data.build import make_loader

    loader = make_loader(ds, batch_size=batch, shuffle=False, num_workers=workers)
    if warm:
        for _ in loader:  # warm-up: worker start, page cache, resized cache
            pass
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0, c0, n = time.perf_counter(), time.process_time(), 0
    for _ in range(passes):
        for b in loader:
            n += len(b["sample_id"])
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    n = max(n, 1)
    return (n / wall, n / max(cpu, 1e-9), 1000 * (r1.ru_stime - r0.ru_stime) / n,
            (r1.ru_minflt - r0.ru_minflt) / n)


def data_wait(ds, workers: int, batch: int, step_s: float, steps: int) -> tuple[float, float]:
    """``(seconds waited for a batch, share of the step)`` when the device takes ``step_s`` per
    batch: the time ``next()`` blocks on the loader, as ``perf/step_data_s`` logs it, while the
    device's compute is simulated by sleeping (it leaves the host cores to the workers). The
    samples are the dataset's, repeated to fill ``steps + 2`` batches (2 warm-up batches)."""
    import torch

    from geosem.data.build import make_loader

    sub = torch.utils.data.Subset(ds, [i % len(ds) for i in range(batch * (steps + 2))])
    it = iter(make_loader(sub, batch_size=batch, shuffle=False, num_workers=workers))
    waits = []
    for k in range(steps + 2):
        t0 = time.perf_counter()
        next(it)
        if k >= 2:
            waits.append(time.perf_counter() - t0)
        time.sleep(step_s)
    wait = statistics.mean(waits)
    return wait, wait / (wait + step_s)


def _ms(fn, *args, **kw) -> tuple[float, object]:
    """CPU milliseconds of this thread (torch and OpenCV run on it with one thread each), which
    other jobs on a shared core do not inflate as they do wall time."""
    t0 = time.thread_time()
    out = fn(*args, **kw)
    return 1000.0 * (time.thread_time() - t0), out


def codec_ms(ds, m) -> float:
    """CPU ms of the two ``cv2.imdecode`` calls of sample ``m`` alone, with the flags
    ``geosem.data.io.read_rgb`` uses (the file read and header parse untimed)."""
    import cv2

    from geosem.data import io

    total = 0.0
    for rel, hw in ((m.grd_rel, ds.grd_hw), (m.sat_rel, ds.sat_hw)):
        buf = io.read_bytes(ds.root / rel)
        fmt, h, w = io.header_size(buf, rel)
        flag = io.reduce_flag(fmt, (h, w), hw)[0]
        flag = io.rgb_flag(flag) or flag
        total += _ms(cv2.imdecode, buf, flag)[0]
    return total


def stage_times(ds, build_dir: Path | None) -> dict[str, float]:
    """Median CPU ms per sample of every stage (module docstring), loading each sample once."""
    from geosem.data import resized
    from geosem.data.sample import collate

    t = {"decode": [], "codec": [], "targets": [], "augment": [], "collate": [], "build": []}
    for i in range(len(ds)):
        m = ds.describe(i)
        dt, views = _ms(ds.prepare, m, images=True, targets=False)
        t["decode"].append(dt)
        if ds.resized is None or not ds.resized.images:
            t["codec"].append(codec_ms(ds, m))
        dt, tg = _ms(ds.prepare, m, images=False, targets=True)
        t["targets"].append(dt)
        dt, aug = _ms(ds.augment, m, {**views, **tg})
        t["augment"].append(dt)
        dt, _ = _ms(collate, [ds.to_sample(m, aug)] * 4)
        t["collate"].append(dt / 4)
        if ds.resized is not None and build_dir is not None:
            saved = ds.resized
            ds.resized = resized.ResizedCache(build_dir / str(i), ds.targets_dir, saved.mode)
            dt, _ = _ms(ds.prepare, m)
            t["build"].append(dt)
            ds.resized = saved
    return {k: statistics.median(v) for k, v in t.items() if v}


CASES = ("demo", "vigor", "vigor+targets", "vigor-paper+targets", "kitti")


def cases(args, cache: Path, wanted: set | None = None) -> list[tuple[str, object, set]]:
    """The cases' data sets; only the synthetic sets the ``wanted`` cases read are generated."""
    wanted = set(CASES) if wanted is None else set(wanted)
    demo_root = bench = Path("-")
    if "demo" in wanted:
        preset = "tiny" if args.quick else "demo"
        demo_root = Path(args.demo_root) if args.demo_root else _synth(cache, preset)
    if wanted - {"demo"} and not (args.vigor_root and args.kitti_root):
        bench = _synth(cache, "bench")
    vigor_root = Path(args.vigor_root) if args.vigor_root else bench / "VIGOR"
    kitti_root = Path(args.kitti_root) if args.kitti_root else bench / "KITTI"
    demo_hw = [64, 128] if args.quick else [128, 256]
    demo_sat = [64, 64] if args.quick else [128, 128]
    vigor = dict(root=str(vigor_root), grd_size=[320, 640], sat_size=[512, 512])
    paper = dict(root=str(vigor_root), grd_size=[714, 1428], sat_size=[630, 630])
    return [
        ("demo", dict(root=str(demo_root / "VIGOR"), grd_size=demo_hw, sat_size=demo_sat), set()),
        ("vigor", vigor, set()),
        ("vigor+targets", vigor, ALL_TARGETS),
        ("vigor-paper+targets", paper, ALL_TARGETS),
        ("kitti", dict(dataset="kitti", root=str(kitti_root), grd_size=[256, 1024], sat_size=[512, 512]),
         set()),
    ]


def _datasets(name, kw, need, modes, split, resized_root: Path) -> dict:
    from geosem.data.build import build_dataset

    split = "test1" if kw.get("dataset") == "kitti" and split == "test" else split
    out = {}
    for mode in modes:
        cfg = _cfg(**kw, resized_cache=mode, resized_dir=str(resized_root / name))
        out[mode] = build_dataset(cfg, split, need_targets=need)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", default="", help="folder for the generated synthetic data (default: temporary)")
    p.add_argument("--demo-root", default="", help="an existing synthetic root with VIGOR/ for the demo case")
    p.add_argument("--vigor-root", default="", help="a real VIGOR root instead of the synthetic bench set")
    p.add_argument("--kitti-root", default="", help="a real KITTI root instead of the synthetic bench set")
    p.add_argument("--split", default="test")
    p.add_argument("--cases", default=",".join(CASES),
                   help="comma-separated cases (module docstring)")
    p.add_argument("--resized", default="off,all",
                   help="comma-separated data.resized_cache modes: off,targets,all")
    p.add_argument("--workers", default="0,2", help="comma-separated worker counts")
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3, help="alternating rounds; the table gives medians")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--no-stages", action="store_true", help="skip the per-stage table")
    p.add_argument("--wait", default="", metavar="STEP_S:BATCH:WORKERS",
                   help="also measure the data wait of a simulated device step, e.g. 0.3:24:2 (the paper's "
                        "global batch 24 at ~0.3 s on one accelerator, 2 workers)")
    p.add_argument("--wait-steps", type=int, default=6)
    p.add_argument("--quick", action="store_true", help="tiny preset for the demo case")
    args = p.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    tmp = tempfile.TemporaryDirectory(prefix="geosem_bench_")
    cache = Path(args.cache or tmp.name)
    resized_root = Path(tmp.name) / "resized"  # always fresh: the warm-up pass builds it
    modes = [m.strip() for m in args.resized.split(",") if m.strip()]
    workers = [int(v) for v in args.workers.split(",")]
    wanted = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = set(wanted) - set(CASES)
    if unknown:
        p.error(f"unknown cases {sorted(unknown)}; known: {', '.join(CASES)}")
    known = cases(args, cache, set(wanted))
    print(f"cpus: {os.cpu_count()}  torch/OpenCV threads: 1  split: {args.split}  repeats: {args.repeats} "
          f"(medians)  load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    head = f"{'case':<21}{'resized':>8}{'samples':>8}{'workers':>8}{'samples/s':>11}{'per worker':>11}"
    print(head + f"{'ms/sample':>10}{'samples/CPU-s':>14}{'sys ms':>8}{'faults':>8}")
    stages, waits = [], []
    for name, kw, need in (c for c in known if c[0] in wanted):
        dss = _datasets(name, kw, need, modes, args.split, resized_root)
        for w in workers:
            runs = {mode: [] for mode in modes}
            for r in range(args.repeats):
                for mode in modes:  # alternate the modes inside every round
                    warm = r == 0 or w > 0
                    runs[mode].append(throughput(dss[mode], w, args.passes, args.batch, warm=warm))
            for mode in modes:
                sps = statistics.median(v[0] for v in runs[mode])
                cps = f"{statistics.median(v[1] for v in runs[mode]):>14.1f}" if w == 0 else f"{'-':>14}"
                if w == 0:  # the loading thread's system time and page faults per sample
                    cps += f"{statistics.median(v[2] for v in runs[mode]):>8.2f}"
                    cps += f"{statistics.median(v[3] for v in runs[mode]):>8.0f}"
                else:
                    cps += f"{'-':>8}{'-':>8}"
                row = f"{name:<21}{mode:>8}{len(dss[mode]):>8}{w:>8}{sps:>11.1f}{sps / max(w, 1):>11.1f}"
                print(row + f"{1000 / sps:>10.1f}" + cps, flush=True)
        if not args.no_stages:
            per = {mode: [] for mode in modes}
            for r in range(args.repeats):
                for mode in modes:
                    per[mode].append(stage_times(dss[mode], resized_root / f"build-{name}-{mode}-{r}"))
            for mode in modes:
                med = {k: statistics.median(d[k] for d in per[mode]) for k in per[mode][0]}
                stages.append((name, mode, med))
        if args.wait:
            step_s, batch, nw = (f(v) for f, v in zip((float, int, int), args.wait.split(":")))
            for mode in modes:
                waits.append((name, mode, *data_wait(dss[mode], nw, batch, step_s, args.wait_steps)))
    if stages:
        cols = ("decode", "targets", "augment", "collate", "build", "codec")
        print("\nstages, CPU ms per sample (0 workers; in brackets: samples per CPU-s of the stage alone; "
              "codec: the imdecode calls inside decode, not added to the sum)")
        print(f"{'case':<21}{'resized':>8}" + "".join(f"{c:>17}" for c in cols) + f"{'sum':>9}")
        for name, mode, t in stages:
            cells = "".join(
                f"{t[c]:>8.2f} ({1000 / max(t[c], 1e-6):>6.0f})" if c in t else f"{'-':>17}" for c in cols
            )
            total = sum(t[c] for c in cols[:4])
            print(f"{name:<21}{mode:>8}{cells}{total:>9.2f}", flush=True)
    if waits:
        print(f"\ndata wait per step at a simulated device step of {args.wait} (STEP_S:BATCH:WORKERS)")
        print(f"{'case':<21}{'resized':>8}{'wait s/step':>13}{'wait share':>12}")
        for name, mode, wait, share in waits:
            print(f"{name:<21}{mode:>8}{wait:>13.3f}{100 * share:>11.0f}%", flush=True)
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Loader throughput: samples/s with 0 and 2 DataLoader workers, at demo and VIGOR sizes.

    python benchmarks/bench_loader.py                 # generates the synthetic data it needs
    python benchmarks/bench_loader.py --cache DIR     # reuse / keep generated data in DIR
    python benchmarks/bench_loader.py --vigor-root /data/VIGOR --kitti-root /data/KITTI

Cases: ``demo`` (synthetic demo-like panoramas 128x256 -> 128x256, tiles 128 -> 128),
``vigor`` (2048x1024 JPEG panorama -> 320x640, 640-px PNG tile -> 512), ``vigor+targets``
(the same with the four synthetic targets attached) and ``kitti`` (375x1242 PNG -> 256x1024,
512-px tile -> 512, north-up window shift). Each case loads every sample ``--passes`` times
(the first, cold pass is not timed) and prints samples/s overall and per worker.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")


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


def throughput(ds, workers: int, passes: int, batch: int) -> float:
    """Samples per second over ``passes`` timed passes (after one warm-up pass)."""
    from geosem.data.build import make_loader

    loader = make_loader(ds, batch_size=batch, shuffle=False, num_workers=workers)
    for _ in loader:  # warm-up: worker start, page cache
        pass
    t0, n = time.perf_counter(), 0
    for _ in range(passes):
        for b in loader:
            n += len(b["sample_id"])
    return n / (time.perf_counter() - t0)


def cases(args, cache: Path) -> list[tuple[str, object, set]]:
    demo_root = Path(args.demo_root) if args.demo_root else _synth(cache, "tiny" if args.quick else "demo")
    bench = None if (args.vigor_root and args.kitti_root) else _synth(cache, "bench")
    vigor_root = Path(args.vigor_root) if args.vigor_root else bench / "VIGOR"
    kitti_root = Path(args.kitti_root) if args.kitti_root else bench / "KITTI"
    demo_hw = [64, 128] if args.quick else [128, 256]
    demo_sat = [64, 64] if args.quick else [128, 128]
    allt = {"grd_depth", "grd_sem", "sat_height", "sat_sem"}
    return [
        ("demo", _cfg(root=str(demo_root / "VIGOR"), grd_size=demo_hw, sat_size=demo_sat), set()),
        ("vigor", _cfg(root=str(vigor_root), grd_size=[320, 640], sat_size=[512, 512]), set()),
        ("vigor+targets", _cfg(root=str(vigor_root), grd_size=[320, 640], sat_size=[512, 512]), allt),
        ("kitti", _cfg(dataset="kitti", root=str(kitti_root), grd_size=[256, 1024], sat_size=[512, 512]),
         set()),
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cache", default="", help="folder for the generated synthetic data (default: temporary)")
    p.add_argument("--demo-root", default="", help="an existing synthetic root with VIGOR/ for the demo case")
    p.add_argument("--vigor-root", default="", help="a real VIGOR root instead of the synthetic bench set")
    p.add_argument("--kitti-root", default="", help="a real KITTI root instead of the synthetic bench set")
    p.add_argument("--split", default="test")
    p.add_argument("--workers", default="0,2", help="comma-separated worker counts")
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--quick", action="store_true", help="tiny preset for the demo case")
    args = p.parse_args(argv)

    import torch

    from geosem.data.build import build_dataset

    torch.set_num_threads(1)
    tmp = None if args.cache else tempfile.TemporaryDirectory(prefix="geosem_bench_")
    cache = Path(args.cache or tmp.name)
    print(f"cpus: {os.cpu_count()}  torch threads: 1  split: {args.split}")
    print(f"{'case':<15}{'samples':>8}{'workers':>9}{'samples/s':>12}{'per worker':>12}{'ms/sample':>11}")
    for name, cfg, need in cases(args, cache):
        split = "test1" if cfg.dataset == "kitti" and args.split == "test" else args.split
        ds = build_dataset(cfg, split, need_targets=need)
        for w in (int(v) for v in args.workers.split(",")):
            sps = throughput(ds, w, args.passes, args.batch)
            row = f"{name:<15}{len(ds):>8}{w:>9}{sps:>12.1f}{sps / max(w, 1):>12.1f}{1000 / sps:>11.1f}"
            print(row, flush=True)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

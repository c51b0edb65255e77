"""Loader throughput of this tree against a base git revision, **in one process, alternating**:
the fair before / after on a machine loaded by other jobs (both versions see the same load).

    OMP_NUM_THREADS=1 nice -n 15 python benchmarks/bench_loader_ab.py --base main --cache data_cache \
        --case vigor+targets --resized targets --rounds 7

The base revision's ``geosem`` package is extracted (``git archive``) to a temporary folder and
imported first; its modules are set aside and this tree's are imported; before every run the
``sys.modules`` entries of the version that runs are put back, so the lazy imports inside
functions resolve to the same version as the code calling them. Each round runs both versions
once (the order alternating between rounds) over the same data set: ``--passes`` passes of the
0-worker loader after an untimed warm-up pass, and reports samples per CPU-second of this process
(``time.process_time``; torch / OpenCV on one thread) as ``bench_loader.py`` does. The table gives
per-round figures and the medians.
"""

from __future__ import annotations

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")
ROOT = Path(__file__).resolve().parents[1]


def _extract(rev: str, dest: Path) -> str:
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", rev], check=True,
                         capture_output=True, text=True).stdout.strip()
    tar = dest / "base.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(tar), sha, "geosem"], check=True)
    with tarfile.open(tar) as t:
        t.extractall(dest / "base", filter="data")
    return sha


def _load(path: Path) -> dict:
    """Import ``geosem`` (and the data modules) from ``path``; returns its ``sys.modules``
    entries and removes them from ``sys.modules``."""
    sys.path.insert(0, str(path))
    try:
        for name in ("geosem", "geosem.data.build", "geosem.data.vigor", "geosem.data.kitti",
                     "geosem.data.config", "geosem.data.synth.generate"):
            importlib.import_module(name)
    finally:
        sys.path.remove(str(path))
    mods = {k: v for k, v in sys.modules.items() if k == "geosem" or k.startswith("geosem.")}
    got = Path(mods["geosem.data.io"].__file__).resolve()
    if not got.is_relative_to(path.resolve()):
        raise RuntimeError(f"imported {got}, not the version under {path}")
    for k in mods:
        del sys.modules[k]
    return mods


def _use(mods: dict) -> None:
    for k in [k for k in sys.modules if k == "geosem" or k.startswith("geosem.")]:
        del sys.modules[k]
    sys.modules.update(mods)


def _dataset(mods: dict, kw: dict, need: set, mode: str, resized_dir: Path, split: str):
    from omegaconf import OmegaConf

    _use(mods)
    cfg = OmegaConf.merge(OmegaConf.structured(mods["geosem.data.config"].DataConfig),
                          dict(kw, resized_cache=mode, resized_dir=str(resized_dir)))
    return mods["geosem.data.build"].build_dataset(cfg, split, need_targets=need)


def _run(mods: dict, ds, passes: int, batch: int, warm: bool) -> float:
    _use(mods)
    loader = mods["geosem.data.build"].make_loader(ds, batch_size=batch, shuffle=False, num_workers=0)
    if warm:
        for _ in loader:
            pass
    c0, n = time.process_time(), 0
    for _ in range(passes):
        for b in loader:
            n += len(b["sample_id"])
    return n / max(time.process_time() - c0, 1e-9)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", default="main", help="git revision to compare against")
    p.add_argument("--cache", default="data_cache", help="folder of the generated synthetic data")
    p.add_argument("--case", default="vigor+targets", help="a bench_loader.py case")
    p.add_argument("--resized", default="targets", help="data.resized_cache mode")
    p.add_argument("--split", default="test")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--passes", type=int, default=5)
    p.add_argument("--batch", type=int, default=4)
    args = p.parse_args(argv)

    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    tmp = tempfile.TemporaryDirectory(prefix="geosem_ab_")
    sha = _extract(args.base, Path(tmp.name))
    versions = {f"base {sha}": _load(Path(tmp.name) / "base"), "this tree": _load(ROOT)}
    _use(versions["this tree"])
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_loader

    class A:
        quick, demo_root, vigor_root, kitti_root = True, "", "", ""

    known = {c[0]: c for c in bench_loader.cases(A, Path(args.cache))}
    if args.case not in known:
        p.error(f"unknown case {args.case!r}; known: {', '.join(known)}")
    _, kw, need = known[args.case]
    dss = {v: _dataset(m, kw, need, args.resized, Path(tmp.name) / f"resized{i}", args.split)
           for i, (v, m) in enumerate(versions.items())}
    print(f"{args.case}, data.resized_cache={args.resized}, {len(next(iter(dss.values())))} samples, "
          f"{args.passes} passes per run, batch {args.batch}, 0 workers, 1 thread; load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    runs = {v: [] for v in versions}
    names = list(versions)
    for r in range(args.rounds):
        for v in names if r % 2 == 0 else names[::-1]:
            runs[v].append(_run(versions[v], dss[v], args.passes, args.batch, warm=r < 2))
        print(f"round {r + 1}: " + "  ".join(f"{v} {runs[v][-1]:.1f}" for v in names), flush=True)
    med = {v: statistics.median(runs[v]) for v in names}
    print("samples/CPU-s, median of the rounds: " + "  ".join(f"{v} {med[v]:.1f}" for v in names)
          + f"  ({100 * (med[names[1]] / med[names[0]] - 1):+.1f} %); load average now "
          + " ".join(f"{v:.1f}" for v in os.getloadavg()))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""``geosem check-data``: validate a dataset root before training and print a summary.

Checks the layout, every label line, every image named by a sample (header, end marker and a
cheap decode: 1/8-size for JPEG), offsets outside the tile and the target coverage; ``--targets``
reads every target file (truncated, NaN / Inf, out of range); ``--dump`` writes what the loader
reads for every sample. Exits 1 when it finds errors.
"""

from __future__ import annotations

import csv
import os
import sys
from collections import Counter
from concurrent.futures import ThreadPoolExecutor

HELP = "validate a VIGOR / KITTI / DReSS-D root and print a summary (counts, bad files, targets)"
DUMP_HEADER = ["sample_id", "city", "pano_path", "sat_path", "gt_row_px", "gt_col_px",
               "gt_east_m", "gt_north_m", "gt_yaw_deg"]
ALL_SPLITS = {"vigor": ["train", "val", "test"], "dressd": ["train", "val", "test"],
              "kitti": ["train", "val", "test1", "test2"]}
MAX_LISTED = 20  # errors printed per category (all are counted)


def add_arguments(p) -> None:
    p.add_argument("--config", default=None,
                   help="take the data.* settings from this config (a shipped name or a YAML file)")
    p.add_argument("--dataset", default=None, choices=["vigor", "kitti", "dressd"],
                   help="required without --config")
    p.add_argument("--root", default=None, help="dataset root (the VIGOR / KITTI folder); required "
                                                "without --config")
    p.add_argument("--split", default="", help="one split (default: all of the dataset's splits)")
    p.add_argument("--label-root", default=None,
                   help="VIGOR label folder: splits | splits_new | splits__corrected")
    p.add_argument("--area", default=None, choices=["same", "cross"])
    p.add_argument("--cities", default=None, help="comma-separated same-area cities")
    p.add_argument("--train-cities", default=None, help="comma-separated cross-area training cities")
    p.add_argument("--test-cities", default=None, help="comma-separated cross-area test cities")
    p.add_argument("--split-dir", default=None, help="KITTI split-file folder (default: the root)")
    p.add_argument("--targets-dir", default=None, help="pseudo-target folder (default: <root>/targets)")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="config overrides with full keys, as in train / eval (data.positives_only=false)")
    p.add_argument("--dump", default=None, metavar="FILE.csv",
                   help="write every sample as the loader reads it (CSV with a header row)")
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="image-check threads")
    p.add_argument("--no-decode", action="store_true", help="check headers and end markers only")
    p.add_argument("--targets", action="store_true",
                   help="also read every pseudo-target file of each split (truncated / unreadable files, "
                        "NaN / Inf / out-of-range values), as the loader does")


def _cities(s: str | None) -> list[str] | None:
    return None if s is None else [c for c in s.split(",") if c]


def data_config(args):
    """The ``data`` section of ``--config`` (default: the typed defaults) with the ``key=value``
    overrides and then the flags applied (skip_bad_samples on: collect all). ValueError when
    neither --config nor --dataset / --root say what to check."""
    from omegaconf import OmegaConf

    from geosem.config import load_config
    from geosem.data.config import DataConfig

    if args.config is None and (args.dataset is None or args.root is None):
        raise ValueError("give --config NAME|FILE (its data.* settings) or both --dataset and --root")
    full = load_config(args.config, list(args.overrides))
    cfg = OmegaConf.merge(OmegaConf.structured(DataConfig), full.data)
    over = {"skip_bad_samples": True}
    for key, val in (("dataset", args.dataset), ("root", args.root),
                     ("label_root", args.label_root), ("area", args.area), ("cities", _cities(args.cities)),
                     ("train_cities", _cities(args.train_cities)), ("test_cities", _cities(args.test_cities)),
                     ("split_dir", args.split_dir), ("targets_dir", args.targets_dir)):
        if val is not None:
            over[key] = val
    return OmegaConf.merge(cfg, over)


class Report:
    """Errors by category; counts per split and city; image sizes; target coverage."""

    def __init__(self):
        self.errors: dict[str, list[str]] = {}
        self.warnings: dict[str, list[str]] = {}
        self.counts: dict[str, Counter] = {}
        self.sizes: dict[str, Counter] = {"ground": Counter(), "satellite": Counter()}
        self.coverage: dict[str, dict[str, tuple[int, int]]] = {}

    def error(self, category: str, msg: str) -> None:
        self.errors.setdefault(category, []).append(msg)

    def warn(self, category: str, msg: str) -> None:
        self.warnings.setdefault(category, []).append(msg)

    def n_errors(self) -> int:
        return sum(len(v) for v in self.errors.values())

    def print(self, out=None) -> None:
        out = out or sys.stdout
        for split, c in self.counts.items():
            cities = ", ".join(f"{k} {v}" for k, v in sorted(c.items()))
            print(f"split {split}: {sum(c.values())} samples ({cities})", file=out)
        for kind, c in self.sizes.items():
            sizes = ", ".join(f"{h}x{w}: {n}" for (h, w), n in c.most_common())
            print(f"{kind} image sizes (HxW): {sizes or 'none read'}", file=out)
        for split, cov in self.coverage.items():
            parts = ", ".join(f"{k} {h}/{n} ({100.0 * h / max(n, 1):.1f}%)" for k, (h, n) in cov.items())
            print(f"split {split}: target coverage: {parts}", file=out)
        for level, table in (("WARNING", self.warnings), ("ERROR", self.errors)):
            for cat, msgs in table.items():
                print(f"{level} {cat}: {len(msgs)}", file=out)
                for m in msgs[:MAX_LISTED]:
                    print(f"  {m}", file=out)
                if len(msgs) > MAX_LISTED:
                    print(f"  ... and {len(msgs) - MAX_LISTED} more", file=out)
        print(f"{'FAILED' if self.n_errors() else 'OK'}: {self.n_errors()} error(s)", file=out)


def _describe_all(ds, split: str, rep: Report) -> list:
    """``(meta | None)`` per sample; val/test use the loader's fixed draws, train a seeded one."""
    import numpy as np
    from tqdm import tqdm

    from geosem.data.io import DataError

    metas = []
    for i in tqdm(range(len(ds)), desc=f"{split} labels", unit="sample",
                  disable=True if len(ds) < 2000 else None, file=sys.stderr):
        rng = np.random.default_rng([int(ds.cfg.eval_seed), i]) if ds.random_per_load else None
        try:
            metas.append(ds.describe(i, rng))
        except DataError as e:
            rep.error("unreadable samples", f"{split}[{i}]: {e}")
            metas.append(None)
    return metas


def _check_offsets(metas, split: str, rep: Report) -> None:
    """A positive outside its tile is an error; a semi-positive (``#semi``) just past the edge
    is a warning (the released VIGOR labels have some, e.g. col 643 of 640)."""
    for m in metas:
        outside = m.outside_tile() if m is not None else None
        if outside:
            msg = f"{split} {outside}"
            if "#semi" in m.sample_id:
                rep.warn("semi-positive offsets outside the tile", msg)
            else:
                rep.error("offsets outside the tile", msg)


def _check_images(paths: dict[str, str], workers: int, decode: bool, rep: Report) -> None:
    """Verify every unique image once, in threads (OpenCV releases the GIL)."""
    from tqdm import tqdm

    from geosem.data.io import DataError, verify_image

    def one(item):
        path, kind = item
        try:
            return kind, path, verify_image(path, decode), None
        except DataError as e:
            return kind, path, None, str(e)

    items = sorted(paths.items())
    with ThreadPoolExecutor(max(1, workers)) as pool:
        for kind, _path, size, err in tqdm(pool.map(one, items), total=len(items), desc="images",
                                           unit="img", disable=True if len(items) < 200 else None,
                                           file=sys.stderr):
            if err:
                rep.error("missing or unreadable images", err)
            else:
                rep.sizes[kind][size] += 1


def _coverage(ds, metas) -> dict[str, tuple[int, int]]:
    from geosem.data.targets import TARGET_KINDS, target_path

    out = {}
    valid = [m for m in metas if m is not None]
    for kind in TARGET_KINDS:
        key = "grd_rel" if kind.startswith("grd") else "sat_rel"
        have = sum(target_path(ds.targets_dir, kind, getattr(m, key)).is_file() for m in valid)
        out[kind] = (have, len(valid))
    return out


def _check_targets(ds, metas, workers: int, rep: Report) -> None:
    """Read every existing target file of the samples as the loader does (the same DataError:
    truncated or unreadable, wrong tensors, NaN / Inf / out-of-range values)."""
    from geosem.data import targets
    from geosem.data.io import DataError

    items = sorted({(kind, getattr(m, "grd_rel" if kind.startswith("grd") else "sat_rel"))
                    for m in metas if m is not None for kind in targets.TARGET_KINDS})
    items = [(k, r) for k, r in items if targets.target_path(ds.targets_dir, k, r).is_file()]
    foreign = bool(ds.cfg.allow_foreign_targets)

    def one(item):
        kind, rel = item
        try:
            targets.read_target(ds.targets_dir, kind, rel, allow_foreign=foreign)
        except (DataError, ValueError, OSError) as e:
            return str(e)
        return None

    with ThreadPoolExecutor(max(1, workers)) as pool:
        for err in pool.map(one, items):
            if err:
                rep.error("bad target files", err)


def dump_rows(ds, metas) -> list[list]:
    rows = []
    for m in metas:
        if m is None:
            continue
        r, c = m.rowcol_native()
        rows.append([m.sample_id, m.city, str(ds.root / m.grd_rel), str(ds.root / m.sat_rel), f"{r:.4f}",
                     f"{c:.4f}", f"{m.xy_m[0]:.4f}", f"{m.xy_m[1]:.4f}", f"{m.yaw_deg:.6f}"])
    return rows


def check(cfg, splits: list[str], workers: int, decode: bool, dump: str | None,
          read_targets: bool = False) -> Report:
    from geosem.data.build import build_dataset
    from geosem.data.io import DataError

    rep, images, rows = Report(), {}, []
    for split in splits:
        try:
            ds = build_dataset(cfg, split)
        except (DataError, ValueError) as e:
            rep.error("layout / configuration", f"split {split}: {e}")
            continue
        for msg in ds.bad_lines:
            rep.error("malformed label lines", msg)
        if len(ds) == 0:
            rep.error("empty splits", f"split {split} has no samples (its label / split files list none)")
        metas = _describe_all(ds, split, rep)
        rep.counts[split] = Counter(m.city for m in metas if m is not None)
        _check_offsets(metas, split, rep)
        rep.coverage[split] = _coverage(ds, metas)
        if read_targets:
            _check_targets(ds, metas, workers, rep)
        for m in metas:
            if m is not None:
                images[str(ds.root / m.grd_rel)] = "ground"
                images[str(ds.root / m.sat_rel)] = "satellite"
        rows += dump_rows(ds, metas)
    _check_images(images, workers, decode, rep)
    if dump:
        with open(dump, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(DUMP_HEADER)
            w.writerows(rows)
    return rep


def run(args) -> int:
    try:
        cfg = data_config(args)
    except ValueError as e:
        print(f"check-data: {e}", file=sys.stderr)
        return 2
    dataset = str(cfg.dataset)
    if dataset not in ALL_SPLITS:
        print(f"check-data: data.dataset={dataset!r} cannot be checked; checkable: {', '.join(ALL_SPLITS)}",
              file=sys.stderr)
        return 2
    if args.split and args.split not in ALL_SPLITS[dataset] + ["test"]:
        print(f"check-data: unknown split '{args.split}'; known: {', '.join(ALL_SPLITS[dataset])}",
              file=sys.stderr)
        return 2
    splits = [args.split] if args.split else ALL_SPLITS[dataset]
    rep = check(cfg, splits, args.workers, not args.no_decode, args.dump, args.targets)
    rep.print()
    if args.dump:
        print(f"wrote {args.dump}")
    return 1 if rep.n_errors() else 0

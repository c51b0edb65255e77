"""The codec floor of the uncached loader: CPU ms of one ``cv2.imdecode`` per image format and
JPEG reduction, on one thread, for the images ``bench_loader.py``'s ``vigor`` cases decode
(2048 x 1024 JPEG panoramas, 640 x 640 PNG tiles; docs/performance.md).

    python benchmarks/bench_codec.py --cache data_cache          # the synthetic bench set there
    python benchmarks/bench_codec.py --vigor-root /data/VIGOR     # real VIGOR images

Each image is read into memory once; every flag is then timed on every image, the flags
alternating inside each of ``--repeats`` rounds, and the table gives the median per image. The
PNG row also times zlib's inflate of the file's IDAT chunks alone (``zlib.decompress``), the part
of a PNG decode no decoder option skips. ``1000 / (jpeg + png)`` at the loader's flags is the
highest uncached samples/CPU-s one core can reach whatever the rest of a sample costs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import sys
import time
import zlib
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")


def png_idat(buf: bytes) -> bytes:
    """The concatenated IDAT payload of a PNG file (its zlib stream)."""
    if buf[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG file (bad signature)")
    pos, out = 8, []
    while pos + 8 <= len(buf):
        (n,) = struct.unpack(">I", buf[pos : pos + 4])
        kind = buf[pos + 4 : pos + 8]
        if kind == b"IDAT":
            out.append(buf[pos + 8 : pos + 8 + n])
        pos += 12 + n
    return b"".join(out)


def cpu_ms(fn, *args) -> float:
    c0 = time.process_time()
    fn(*args)
    return (time.process_time() - c0) * 1000.0


def images(root: Path, n: int) -> tuple[list[bytes], list[bytes]]:
    pano = sorted(root.glob("*/panorama/*.jpg"))[:n]
    sat = sorted(root.glob("*/satellite/*.png"))[:n]
    if not pano or not sat:
        raise SystemExit(f"{root}: expected VIGOR's <city>/panorama/*.jpg and <city>/satellite/*.png")
    return [p.read_bytes() for p in pano], [p.read_bytes() for p in sat]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", default="data_cache", help="folder of the synthetic bench set (made if absent)")
    p.add_argument("--vigor-root", default="", help="a real VIGOR root instead of the synthetic bench set")
    p.add_argument("--images", type=int, default=16, help="images of each format")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args(argv)

    import cv2

    cv2.setNumThreads(1)
    if args.vigor_root:
        root = Path(args.vigor_root)
    else:
        from geosem.data.synth.generate import generate

        root = Path(args.cache) / "bench"
        generate("bench", root, seed=0, progress=False)
        root = root / "VIGOR"
    jpgs, pngs = images(root, args.images)
    import numpy as np

    rgb = getattr(cv2, "IMREAD_COLOR_RGB", cv2.IMREAD_COLOR)
    jpg_arr = [np.frombuffer(b, np.uint8) for b in jpgs]
    png_arr = [np.frombuffer(b, np.uint8) for b in pngs]
    rows = [  # (name, inputs, decode)
        ("jpeg full", jpg_arr, lambda b: cv2.imdecode(b, rgb)),
        (
            "jpeg 1/2 (the loader's at 320x640)",
            jpg_arr,
            lambda b: cv2.imdecode(b, cv2.IMREAD_REDUCED_COLOR_2),
        ),
        ("jpeg 1/4", jpg_arr, lambda b: cv2.imdecode(b, cv2.IMREAD_REDUCED_COLOR_4)),
        ("jpeg 1/8", jpg_arr, lambda b: cv2.imdecode(b, cv2.IMREAD_REDUCED_COLOR_8)),
        ("png full (the loader's)", png_arr, lambda b: cv2.imdecode(b, rgb)),
        ("png: zlib inflate of IDAT alone", [png_idat(b) for b in pngs], zlib.decompress),
    ]
    times: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    for _ in range(args.repeats):
        for name, data, fn in rows:
            for b in data:
                times[name].append(cpu_ms(fn, b))
    pano = cv2.imdecode(jpg_arr[0], cv2.IMREAD_COLOR).shape
    tile = cv2.imdecode(png_arr[0], cv2.IMREAD_COLOR).shape
    print(
        f"OpenCV {cv2.__version__}, 1 thread; {len(jpgs)} panoramas {pano[1]}x{pano[0]}, "
        f"{len(pngs)} tiles {tile[1]}x{tile[0]}; {args.repeats} rounds; CPU ms per image (median)"
    )
    print(f"{'decode':<42} {'ms':>7}")
    for name, _, _ in rows:
        print(f"{name:<42} {statistics.median(times[name]):7.2f}")
    floor = statistics.median(times[rows[1][0]]) + statistics.median(times[rows[4][0]])
    print(
        f"codec floor (jpeg 1/2 + png): {floor:.2f} ms -> at most {1000 / floor:.1f} samples/CPU-s uncached"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

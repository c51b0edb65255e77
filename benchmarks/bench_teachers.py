"""Throughput of `geosem targets` per teacher at real image and input sizes, tiny random models, CPU.

Builds a VIGOR-layout tree of random 2048x1024 panoramas and 640x640 tiles plus a KITTI-layout
tree of 375x1242 frames, saves the tiny teachers of ``geosem.teachers.tiny`` (their compute is
far below the real models': these figures measure the pipeline around the network: decoding,
resizing, tiling, the scale rule, stitching, writing) and times the whole loop
(``run_teacher``: decode, predict, resize to the store size, write) per image::

    python benchmarks/bench_teachers.py [--n 3] [--threads 2] [--device cpu]

On a GPU / NPU node, with the real weights, the same loop runs sharded over the devices:

    torchrun --nproc_per_node 8 -m geosem targets --dataset vigor --root /data/VIGOR \\
        --teacher sam3 --weights /weights/sam3 --view grd
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

import cv2  # noqa: E402
import numpy as np  # noqa: E402


def _tree(root: Path, n: int) -> tuple[Path, Path]:
    rng = np.random.default_rng(0)
    vigor, kitti = root / "VIGOR", root / "KITTI"
    drive = kitti / "raw_data/2011_09_26/2011_09_26_drive_0001_sync/image_02/data"
    for folder in (vigor / "City/panorama", vigor / "City/satellite", drive):
        folder.mkdir(parents=True)
    def img(h, w):
        return rng.integers(0, 255, (h, w, 3), np.uint8)

    for i in range(n):
        cv2.imwrite(str(vigor / f"City/panorama/p{i},0,0,.jpg"), img(1024, 2048))
        cv2.imwrite(str(vigor / f"City/satellite/satellite_{i}_0.png"), img(640, 640))
        cv2.imwrite(str(drive / f"{i:010d}.png"), img(375, 1242))
    (kitti / "raw_data/2011_09_26/calib_cam_to_cam.txt").write_text(
        "P_rect_02: 721.5 0 609.6 44.9 0 721.5 172.9 0.2 0 0 1 0.003\n")
    return vigor, kitti


def _cases(root: Path):
    from geosem.teachers import tiny

    dav2 = tiny.save_tiny_dav2(root / "dav2")
    sam3 = tiny.save_tiny_sam3(root / "sam3", image_size=1008)
    src, da2 = tiny.save_fake_da2(root / "DA-2")
    # name, dataset, teacher, view, camera, weights, extra options
    return [
        ("da2 panorama 2048x1024 -> 546x1092", "vigor", "da2", "grd", "equirect", da2, {"source": str(src)}),
        ("dav2 satellite 640 -> 518x518", "vigor", "dav2", "sat", "satellite", dav2, {}),
        ("dav2 KITTI 375x1242 -> 518x1722", "kitti", "dav2", "grd", "pinhole", dav2, {}),
        ("sam3 panorama 2048x1024 -> 6 tiles of 1008", "vigor", "sam3", "grd", "equirect", sam3, {}),
        ("sam3 satellite 640 -> 1008", "vigor", "sam3", "sat", "satellite", sam3, {}),
    ]


def _bench(case, roots, out: Path, device) -> tuple[float, float]:
    from geosem.teachers.base import TeacherOptions, build_teacher
    from geosem.teachers.runner import DEFAULT_STORE, run_teacher
    from geosem.teachers.walk import CAM_HEIGHT_M, list_images

    name, dataset, teacher, view, camera, weights, extra = case
    opts = TeacherOptions(view=view, camera=camera, weights=str(weights), device=device,
                          cam_height_m=CAM_HEIGHT_M[dataset], **extra)
    t0 = time.perf_counter()
    model = build_teacher(teacher, opts)
    load_s = time.perf_counter() - t0
    items = list_images(dataset, roots[dataset], view)
    t0 = time.perf_counter()
    run_teacher(model, items, out / name.split()[0] / view / camera, DEFAULT_STORE[camera], progress=False)
    return len(items) / (time.perf_counter() - t0), load_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3, help="images per case")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    import torch

    from devices import resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device).device
    print(f"device {device}, torch threads {torch.get_num_threads()}, {args.n} images per case", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        vigor, kitti = _tree(root, args.n)
        roots = {"vigor": vigor, "kitti": kitti}
        for case in _cases(root):
            rate, load_s = _bench(case, roots, root / "targets", device)
            print(f"{case[0]:<46} {rate:7.3f} samples/s  ({1 / rate:6.2f} s/sample; load {load_s:.1f} s)",
                  flush=True)


if __name__ == "__main__":
    main()

"""Teacher-like targets: what DA^2, Depth Anything V2 and SAM3 would give, derived from the exact ones.

The paper learns from frozen teachers, not from exact geometry. ``derive(root, cfg)`` reads the
exact targets of a synthetic data set (``<root>/targets``, producer ``synthetic-exact``) and
writes, through the same cache API, a second folder (``<root>/targets_teacher_like``, producer
``synthetic-teacher-like``, every parameter and the seed in its provenance, so the loader
refuses a mix). ``data.synthetic_targets: teacher_like`` selects it. Every draw is seeded by
``(data.teacher_like.seed, image path)``, so one image's targets do not depend on the others.

- ``grd_depth`` (DA^2 SphereViT, then the project's own scale rule): the exact radial depth is
  blurred in log space across depth edges (normalised convolution over valid pixels: near and far
  surfaces mix at occlusion boundaries as a smooth network output does), multiplied by a smooth
  log-normal error field (the teacher's relative depth drifts over the view), divided by its
  median (scale-free, as the teacher's output is), and made metric by
  :func:`geosem.teachers.scale.metric_depth` (camera height / P95 of the lower-region drops).
- ``sat_height`` (Depth Anything V2 on the tile): exact height + a smooth additive error, blurred
  (building edges become ramps), then min-max normalised with raw percentiles by
  :func:`geosem.teachers.dav2.sat_height`.
- ``grd_sem`` / ``sat_sem`` (SAM3 text prompts): hard labels of the exact classes; per class the
  boundary is eroded or dilated by up to ``mask_boundary_px`` pixels, connected components
  smaller than ``mask_miss_area`` of the image are missed with probability ``mask_miss_prob``,
  a share ``mask_confusion_prob`` of components gets another class, and every kept component a
  confidence drawn from ``U(mask_score_min, 1)`` (SAM3's mask x instance x presence score).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from geosem.data import targets as T

PRODUCER = "synthetic-teacher-like"
VERSION = "1"
EXACT_DIR = T.SYNTHETIC_TARGET_DIRS["exact"]
TEACHER_LIKE_DIR = T.SYNTHETIC_TARGET_DIRS["teacher_like"]
MARKER = "teacher_like.json"
KINDS = ("grd_depth", "sat_height", "grd_sem", "sat_sem")
CAM_HEIGHT_M = {"vigor": 2.5, "kitti": 1.65, "dressd": 2.5}
PANORAMIC = ("vigor", "dressd")  # equirectangular ground views (wrap horizontally)


# ---------------------------------------------------------------- small image helpers
def _rng(seed: int, rel: str, kind: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{kind}:{rel}".encode()).digest()
    return np.random.default_rng([int(seed), int.from_bytes(digest[:8], "little")])


def _pad(x: np.ndarray, r: int, wrap: bool) -> np.ndarray:
    """Pad the last two axes by ``r``: circular across columns when ``wrap``, edge otherwise."""
    if r <= 0:
        return x
    pad = [(0, 0)] * (x.ndim - 2)
    x = np.pad(x, pad + [(r, r), (0, 0)], mode="edge")
    return np.pad(x, pad + [(0, 0), (r, r)], mode="wrap" if wrap else "edge")


def gaussian_blur(x: np.ndarray, sigma_px: float, wrap: bool) -> np.ndarray:
    """Gaussian blur of ``x [H, W]`` (float32); panoramas wrap across the seam."""
    if sigma_px <= 0:
        return x.astype(np.float32)
    r = int(np.ceil(3 * sigma_px))
    y = cv2.GaussianBlur(_pad(x.astype(np.float32), r, wrap), (2 * r + 1, 2 * r + 1), sigma_px,
                         borderType=cv2.BORDER_REPLICATE)
    return y[r:-r, r:-r]


def smooth_noise(
    shape: tuple[int, int], scale_frac: float, rng: np.random.Generator, wrap: bool
) -> np.ndarray:
    """Zero-mean, unit-std noise ``[H, W]`` correlated over ``scale_frac`` of the width."""
    h, w = shape
    k = max(1, int(scale_frac * w / 4))  # blur at a coarse size, sigma 4 coarse pixels
    small = rng.standard_normal((max(2, -(-h // k)), max(2, -(-w // k)))).astype(np.float32)
    small = gaussian_blur(small, 4.0 if scale_frac > 0 else 0.0, wrap)
    big = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    big -= big.mean()
    return big / max(float(big.std()), 1e-6)


def _morph(mask: np.ndarray, r: int, dilate: bool, wrap: bool) -> np.ndarray:
    if r <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    op = cv2.dilate if dilate else cv2.erode
    return op(_pad(mask.astype(np.uint8), r, wrap), kernel)[r:-r, r:-r].astype(bool)


# ---------------------------------------------------------------- the three imitations
def depth_like(exact: dict, rays: np.ndarray, cam_height_m: float, cfg, rng, wrap: bool) -> dict:
    """DA^2-like ``grd_depth`` from the exact one (module docstring)."""
    d, ok = exact["depth_m"].astype(np.float32), exact["valid"].astype(bool) & (exact["depth_m"] > 0)
    w = d.shape[1]
    logd = np.where(ok, np.log(np.maximum(d, 1e-3)), 0.0).astype(np.float32)
    sigma = float(cfg.depth_edge_blur) * w
    num, den = gaussian_blur(logd * ok, sigma, wrap), gaussian_blur(ok.astype(np.float32), sigma, wrap)
    logd = np.where(ok, num / np.maximum(den, 1e-6), 0.0)
    logd += float(cfg.depth_mul_sigma) * smooth_noise(d.shape, float(cfg.depth_mul_scale), rng, wrap)
    rel = np.where(ok, np.exp(logd - np.median(logd[ok]) if ok.any() else logd), 0.0).astype(np.float32)
    from geosem.teachers.scale import metric_depth

    return metric_depth(rel, rays, cam_height_m, float(cfg.depth_max_m), valid=ok)


def height_like(exact: dict, cfg, rng) -> dict:
    """Depth-Anything-V2-like ``sat_height`` from the exact one (module docstring)."""
    h = exact["height"].astype(np.float32)
    w = h.shape[1]
    raw = h + float(cfg.height_noise_sigma) * smooth_noise(h.shape, float(cfg.height_noise_scale), rng, False)
    raw = gaussian_blur(raw, float(cfg.height_blur) * w, False)
    from geosem.teachers.dav2 import sat_height

    return sat_height(raw)


def labels_of(probs: np.ndarray) -> np.ndarray:
    """Hard class per pixel (``-1``: none) from soft probs ``[3, H, W]`` (argmax where >= 0.5)."""
    p = probs.astype(np.float32)
    lab = p.argmax(0)
    return np.where(p.max(0) >= 0.5, lab, -1)


def masks_like(exact: dict, cfg, rng, wrap: bool) -> dict:
    """SAM3-like ``*_sem`` from the exact one (module docstring)."""
    lab = labels_of(exact["probs"])
    n_cls, (h, w) = exact["probs"].shape[0], lab.shape
    area_min = float(cfg.mask_miss_area) * h * w
    out = np.zeros((n_cls, h, w), np.float32)
    for c in range(n_cls):
        r = int(rng.integers(0, int(cfg.mask_boundary_px) + 1))
        mask = _morph(lab == c, r, bool(rng.random() < 0.5), wrap)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < area_min and rng.random() < float(cfg.mask_miss_prob):
                continue  # a missed small object
            cls = c
            if rng.random() < float(cfg.mask_confusion_prob):
                cls = int((c + rng.integers(1, n_cls)) % n_cls)  # another class
            score = rng.uniform(float(cfg.mask_score_min), 1.0)
            out[cls][comp == k] = np.maximum(out[cls][comp == k], score)
    total = out.sum(0)
    out /= np.maximum(total, 1.0)[None]  # like the SAM3 producer: sum over classes <= 1
    return {"probs": out.astype(np.float16)}


# ---------------------------------------------------------------- the derivation pass
def provenance(kind: str, size_hw, cfg, exact_prov: dict) -> T.Provenance:
    params = {k: v for k, v in _params(cfg).items() if k.split("_")[0] in _PARAM_PREFIX[kind]}
    extra = {"params": params, "seed": int(cfg.seed), "exact": exact_prov.get("extra", {}),
             "exact_version": exact_prov.get("producer_version", "")}
    return T.Provenance(PRODUCER, VERSION, list(size_hw), extra=extra)


_PARAM_PREFIX = {
    "grd_depth": ("depth",), "sat_height": ("height",), "grd_sem": ("mask",), "sat_sem": ("mask",)
}


def _params(cfg) -> dict:
    from omegaconf import OmegaConf

    d = OmegaConf.to_container(cfg) if OmegaConf.is_config(cfg) else asdict(cfg)
    return {k: (float(v) if isinstance(v, float) else v) for k, v in sorted(d.items()) if k != "seed"}


def expected_provenance(root: Path, kind: str, cfg) -> T.Provenance | None:
    """The provenance the teacher-like ``kind`` folder must carry (None: no exact manifest)."""
    m = T.read_manifest(Path(root) / EXACT_DIR, kind, missing_ok=True)
    if m is None:
        return None
    return provenance(kind, m["provenance"]["input_size"], cfg, m["provenance"])


def is_current(root: Path, cfg) -> bool:
    """True when every teacher-like kind present in the exact folder was derived with ``cfg``."""
    root = Path(root)
    for kind in KINDS:
        want = expected_provenance(root, kind, cfg)
        if want is None:
            continue
        m = T.read_manifest(root / TEACHER_LIKE_DIR, kind, missing_ok=True)
        exact = T.read_manifest(root / EXACT_DIR, kind)
        if m is None or m["config_hash"] != want.config_hash() or m["n_files"] != exact["n_files"]:
            return False
    return True


def _kitti_rays(root: Path, rel: str, hw) -> np.ndarray:
    from geosem.data.kitti import read_intrinsics
    from geosem.teachers.scale import pinhole_rays

    date = Path(rel).parts[1]  # raw_data/<date>/<drive>/image_02/data/<frame>.png
    return pinhole_rays(read_intrinsics(root / "raw_data" / date / "calib_cam_to_cam.txt"), *hw)


def _image_rel(target_rel: str) -> str:
    """An image path (relative to the data-set root) of a target file (the cache ignores extensions)."""
    return target_rel[: -len(T.SUFFIX)] + ".png"


def _fresh(out_dir: Path) -> None:
    """Empty a teacher-like folder written before (it has the marker); refuse any other folder."""
    if out_dir.exists() and any(out_dir.iterdir()):
        if not (out_dir / MARKER).is_file():
            raise ValueError(f"{out_dir} exists and was not written by the teacher-like derivation; "
                             "move it away or set data.targets_dir")
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)


def derive(root: str | Path, cfg, dataset: str = "vigor", progress: bool = False) -> dict:
    """Write ``<root>/targets_teacher_like`` from ``<root>/targets``; returns files per kind."""
    from tqdm import tqdm

    from geosem.teachers.scale import equirect_rays

    root = Path(root)
    if dataset not in CAM_HEIGHT_M:
        known = ", ".join(CAM_HEIGHT_M)
        raise ValueError(f"teacher-like targets: unknown dataset {dataset!r}; known: {known}")
    exact_dir, out_dir = root / EXACT_DIR, root / TEACHER_LIKE_DIR
    _fresh(out_dir)
    (out_dir / MARKER).write_text("{}\n", encoding="utf-8")  # marks the folder as ours while writing
    counts, rays_cache = {}, {}
    for kind in KINDS:
        m = T.read_manifest(exact_dir, kind, missing_ok=True)
        if m is None:
            continue
        files = sorted(p for p in (exact_dir / kind).rglob("*" + T.SUFFIX) if not p.name.startswith("."))
        prov = provenance(kind, m["provenance"]["input_size"], cfg, m["provenance"])
        for path in tqdm(files, desc=f"teacher-like {kind}", disable=not progress):
            rel = _image_rel(path.relative_to(exact_dir / kind).as_posix())
            exact = T.read_target(exact_dir, kind, rel)
            rng = _rng(cfg.seed, rel, kind)
            wrap = dataset in PANORAMIC and kind.startswith("grd")
            if kind == "grd_depth":
                hw = exact["depth_m"].shape
                if dataset in PANORAMIC:
                    rays = rays_cache.setdefault(hw, equirect_rays(*hw))
                else:
                    rays = _kitti_rays(root, rel, hw)
                tensors = depth_like(exact, rays, CAM_HEIGHT_M[dataset], cfg, rng, wrap)
            elif kind == "sat_height":
                tensors = height_like(exact, cfg, rng)
            else:
                tensors = masks_like(exact, cfg, rng, wrap)
            T.write_target(out_dir, kind, rel, tensors, prov)
        T.write_manifest(out_dir, kind, prov, len(files))
        counts[kind] = len(files)
    (out_dir / MARKER).write_text(
        json.dumps({"params": _params(cfg), "seed": int(cfg.seed), "files": counts}, indent=2) + "\n",
        encoding="utf-8")
    return counts


def ensure(cfg, progress: bool = True) -> dict | None:
    """For ``data.synthetic_targets: teacher_like`` with the default folder: derive the
    teacher-like targets when they are missing or were derived with other parameters."""
    d = cfg.data
    if str(d.synthetic_targets) != "teacher_like" or d.targets_dir:
        return None
    root = Path(d.root)
    if not (root / EXACT_DIR).is_dir():
        raise FileNotFoundError(f"data.synthetic_targets=teacher_like: no exact targets in "
                                f"{root / EXACT_DIR} to derive them from (synthetic sets only)")
    if is_current(root, d.teacher_like):
        return None
    import sys

    print(f"deriving teacher-like targets into {root / TEACHER_LIKE_DIR} ...", file=sys.stderr)
    return derive(root, d.teacher_like, str(d.dataset), progress=progress)

"""The shared part of every loader: sample metadata -> the sample dict of docs/contracts.md.

A dataset subclass indexes its label files and implements :meth:`CrossViewDataset.describe`
(everything about sample ``i`` except pixels: paths, pose, roll, tile warp). This class decodes
the images, applies the roll / tile warp, attaches the pseudo-targets and handles bad samples.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from geosem.data import resized
from geosem.data.io import DataError, inside_root, read_rgb, resize_map
from geosem.geometry import SE2, SatelliteCanvas

log = logging.getLogger(__name__)

TARGET_KINDS = ("grd_depth", "grd_sem", "sat_height", "sat_sem")


@dataclass
class SampleMeta:
    """Sample ``i`` without pixels. Metres are in the sample's satellite frame (the presented
    tile: north-up unless ``sat_warp`` rotates it)."""

    sample_id: str
    city: str
    grd_rel: str  # ground image path relative to the dataset root
    sat_rel: str  # satellite tile path relative to the dataset root
    camera: str  # equirect | pinhole
    cam_height_m: float
    sat_native_px: int  # native tile size (square tiles)
    mpp_native: float  # metres per pixel of the native tile
    xy_m: tuple[float, float]  # camera (east, north) in the satellite frame
    yaw_deg: float  # compass yaw of the ground frame's forward axis
    roll_cols: int = 0  # equirect: torch.roll(grd, -roll_cols, -1) at the input width
    K_native: np.ndarray | None = None  # pinhole intrinsics [3, 3] at grd_native_hw
    grd_native_hw: tuple[int, int] | None = None
    sat_warp: tuple[float, float, float] | None = None  # T_nat_from_sat as (yaw_deg, east_m, north_m)
    extra: dict[str, float] = field(default_factory=dict)  # additional float keys (prior_yaw_deg)

    def rowcol_native(self) -> tuple[float, float]:
        n = self.sat_native_px
        rc = SatelliteCanvas(n, n, self.mpp_native).to_pixels(torch.tensor(self.xy_m, dtype=torch.float64))
        return float(rc[0]), float(rc[1])

    def outside_tile(self) -> str | None:
        """Why the camera is not on its tile (None when it is): the check of ``check-data`` and
        of the loader. A semi-positive (``#semi``) may lie just past the edge (the released VIGOR
        labels have some); callers treat it as a warning."""
        r, c = self.rowcol_native()
        n = self.sat_native_px
        if 0 <= r < n and 0 <= c < n:
            return None
        return (f"{self.sample_id}: camera at (row {r:.1f}, col {c:.1f}) outside the {n}x{n} tile "
                f"{self.sat_rel}")


GRD_TARGET_DTYPES = {"tgt_grd_depth": torch.float32, "tgt_grd_depth_valid": torch.bool,
                     "tgt_grd_sem": None}  # None: the dtype it was read in (BATCH_DTYPES)

# Keys whose item dtype may differ from the batch's: a soft-class map stays in the dtype it was
# read or averaged in (float16 for the stored float16 maps and the resized cache's exact float16
# form) and :func:`collate` writes it into the float32 batch in the same pass as the stacking:
# one conversion instead of a float32 copy per item and a second one per batch (docs/contracts.md).
BATCH_DTYPES = {"tgt_grd_sem": torch.float32, "tgt_sat_sem": torch.float32}


def chw(img: np.ndarray) -> torch.Tensor:
    """``uint8 [H, W, C]`` -> a contiguous ``[C, H, W]`` tensor (``cv2.split``: about 2.5 times
    faster than torch's copy of the permuted view; a contiguous tile also stacks about 10 times
    faster in ``collate`` than the permuted view)."""
    planes = cv2.split(np.ascontiguousarray(img))
    out = np.empty((len(planes), *img.shape[:2]), img.dtype)
    for i, plane in enumerate(planes):
        out[i] = plane
    return torch.from_numpy(out)


def rolled(arr: np.ndarray, k: int, dtype: torch.dtype, hwc: bool = False) -> torch.Tensor:
    """``torch.roll(x, -k, dims=-1).to(dtype)`` of ``x = torch.from_numpy(arr)`` (``hwc``: an
    ``[H, W, C]`` image, returned ``[C, H, W]``) in a single copy (a uint8 image: :func:`chw`
    and the roll of its planes, two contiguous copies, faster than one permuted copy); the
    same values as ``np.roll(arr, -k, axis=-1)`` (axis 1 of an image) converted to ``dtype``."""
    if hwc and arr.dtype == np.uint8 and dtype == torch.uint8:
        src = chw(arr)
        if int(k) % src.shape[-1] == 0:
            return src
        hwc = False
    else:
        src = torch.from_numpy(np.ascontiguousarray(arr))
    src = src.permute(2, 0, 1) if hwc else src
    out = torch.empty(src.shape, dtype=dtype)
    w = src.shape[-1]
    k = int(k) % w
    out[..., : w - k].copy_(src[..., k:])
    if k:
        out[..., w - k :].copy_(src[..., :k])
    return out


def tile_warp_matrix(warp: tuple[float, float, float], size: int, mpp: float) -> np.ndarray:
    """cv2 ``[2, 3]`` map from presented-tile pixels to native-tile pixels (both ``size`` px at
    ``mpp``) for ``T_nat_from_sat = warp``; computed through the geometry module on 3 points."""
    canvas = SatelliteCanvas(size, size, mpp)
    rc_out = torch.tensor([[0.5, 0.5], [0.5, size - 0.5], [size - 0.5, 0.5]], dtype=torch.float64)
    T = SE2.from_yaw_t(torch.tensor([warp[0]]), torch.tensor([[warp[1], warp[2]]]))
    xy_nat = T.apply(canvas.to_metres(rc_out).float()[None])[0].double()
    rc_in = canvas.to_pixels(xy_nat)
    src = (rc_out[:, [1, 0]] - 0.5).float().numpy()  # cv2 (x, y), integer pixel centres
    dst = (rc_in[:, [1, 0]] - 0.5).float().numpy()
    return cv2.getAffineTransform(src, dst)


def warp_tile(arr: np.ndarray, M: np.ndarray, interp: int, channels_first: bool = False) -> np.ndarray:
    """Apply :func:`tile_warp_matrix` to ``[H, W]``, ``[H, W, C]`` or (``channels_first``)
    ``[C, H, W]`` arrays; zero outside the native tile."""
    chw = channels_first and arr.ndim == 3
    a = np.ascontiguousarray(np.moveaxis(arr, 0, -1)) if chw else arr
    h, w = a.shape[:2]
    out = cv2.warpAffine(a, M, (w, h), flags=interp | cv2.WARP_INVERSE_MAP, borderValue=0)
    if out.ndim == 2 and a.ndim == 3:
        out = out[..., None]
    return np.ascontiguousarray(np.moveaxis(out, -1, 0)) if chw else out


class CrossViewDataset(torch.utils.data.Dataset):
    """Base of the VIGOR / KITTI / DReSS-D loaders. ``need_targets`` names the ``tgt_*`` kinds
    to attach (``grd_depth``, ``grd_sem``, ``sat_height``, ``sat_sem``)."""

    def __init__(self, cfg, split: str, need_targets=None):
        self.cfg = cfg
        self.split = split
        self.root = Path(cfg.root)
        self.grd_hw = (int(cfg.grd_size[0]), int(cfg.grd_size[1]))
        self.sat_hw = (int(cfg.sat_size[0]), int(cfg.sat_size[1]))
        self.need_targets = set(need_targets or ())
        unknown = self.need_targets - set(TARGET_KINDS)
        if unknown:
            raise ValueError(f"unknown target kinds {sorted(unknown)}; known: {', '.join(TARGET_KINDS)}")
        from geosem.data.targets import default_targets_dir

        self.targets_dir = default_targets_dir(cfg, self.root)
        mode = resized.check_mode(str(cfg.resized_cache))
        resized_dir = Path(cfg.resized_dir) if cfg.resized_dir else self.targets_dir / "resized"
        self.resized = None if mode == "off" else resized.ResizedCache(
            resized_dir, self.targets_dir, mode, bool(cfg.allow_foreign_targets))
        self.bad_lines: list[str] = []  # malformed label lines skipped (skip_bad_samples)
        self.bad_samples: dict[int, str] = {}  # index -> error, in this process

    # ---- to implement -------------------------------------------------------------------
    def __len__(self) -> int:
        raise NotImplementedError

    def describe(self, i: int, rng: np.random.Generator | None = None) -> SampleMeta:
        raise NotImplementedError

    # ---- randomness ---------------------------------------------------------------------
    @property
    def random_per_load(self) -> bool:
        return self.split == "train"

    def rng(self, i: int) -> np.random.Generator:
        """Train: a fresh draw from torch's (per-worker seeded) RNG; val/test: fixed per index."""
        if self.random_per_load:
            return np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        return np.random.default_rng([int(self.cfg.eval_seed), int(i)])

    # ---- loading ------------------------------------------------------------------------
    def __getitem__(self, i: int) -> dict:
        if not self.cfg.skip_bad_samples:
            return self.load(i)
        n = len(self)
        tries, last = min(n, 16), ""
        for step in range(tries):
            j = (i + step) % n  # deterministic replacement: the next sample
            try:
                return self.load(j)
            except DataError as e:
                self.bad_samples[j] = last = str(e)
                log.warning("skipping bad sample %d (%d so far in this process): %s", j,
                            len(self.bad_samples), e)
        raise DataError(f"{tries} consecutive samples from index {i} are unreadable; last: {last}")

    def load(self, i: int) -> dict:
        """Sample ``i``: :meth:`prepare` (decode + resize, or the resized cache), then
        :meth:`augment` (roll / warp) and the tensors of docs/contracts.md."""
        m = self.describe(i)
        outside = m.outside_tile()
        if outside and "#semi" not in m.sample_id:  # check-data's rule: an error for a positive
            raise DataError(f"{self.split} {outside} (a label offset outside the tile; check-data "
                            f"reports it)")
        return self.to_sample(m, self.augment(m, self.prepare(m)))

    # ---- stages: prepare (decode, targets) -> augment -> to_sample ------------------------
    def prepare(self, m: SampleMeta, images: bool = True, targets: bool = True) -> dict:
        """Both views at the input size, before augmentation: ``grd`` uint8 ``[Hg, Wg, 3]``,
        ``grd_native`` ``(h, w)``, ``sat`` uint8 ``[Hs, Ws, 3]`` (``images``) and the ``tgt_*``
        arrays of the needed kinds (``targets``); from the resized cache when it is on."""
        out = {}
        for view in ("grd", "sat"):
            out.update(self._view(m, view, images, targets))
        return out

    def _view(self, m: SampleMeta, view: str, images: bool, targets: bool) -> dict:
        kinds = [k for k in resized.VIEW_KINDS[view] if k in self.need_targets]
        cache = self.resized
        if cache is None or not (targets and kinds or images and cache.images):
            return self._view_uncached(m, view, images, kinds if targets else [])
        rel, hw = self._rel_hw(m, view)
        image = self.root / rel if cache.images else None
        keys = [k for kind in (kinds if targets else []) for k in resized.KIND_KEYS[kind]]
        keys += list(resized.IMAGE_KEYS) if images and cache.images else []
        got = cache.read(view, hw, rel, image, kinds, keys)
        if got is None:  # missing or stale: build every cached part of this view from the sources
            stamp = cache.stamp(hw, rel, image, kinds)
            full = self._view_uncached(m, view, cache.images, kinds, raw=True)
            cache.write(view, hw, rel, full, stamp)
            got = {k: full[k] for k in keys}
        out = self._named(view, got)
        if images and not cache.images:
            out.update(self._view_uncached(m, view, True, []))
        return out

    def _rel_hw(self, m: SampleMeta, view: str) -> tuple[str, tuple[int, int]]:
        rel, hw = (m.grd_rel, self.grd_hw) if view == "grd" else (m.sat_rel, self.sat_hw)
        inside_root(self.root, rel)  # image, target and cache paths all derive from rel
        return rel, hw

    @staticmethod
    def _named(view: str, arrays: dict) -> dict:
        """Cache keys ``rgb`` / ``native_hw`` -> the view's ``grd`` / ``grd_native`` names."""
        out = {k: v for k, v in arrays.items() if k not in resized.IMAGE_KEYS}
        if "rgb" in arrays:
            out[view] = arrays["rgb"]
            out[view + "_native"] = tuple(int(v) for v in arrays["native_hw"])
        return out

    def _view_uncached(self, m: SampleMeta, view: str, images: bool, kinds, raw: bool = False) -> dict:
        """Decode / resize from the sources; ``raw``: the cache's names (``rgb``, ``native_hw``)."""
        rel, hw = self._rel_hw(m, view)
        out = {}
        if images:
            img, native = read_rgb(self.root / rel, hw)
            if view == "sat" and (native[0] != native[1] or native[0] != m.sat_native_px):
                raise DataError(
                    f"{self.root / rel}: tile is {native[0]}x{native[1]}, expected a square "
                    f"{m.sat_native_px}x{m.sat_native_px} tile"
                )
            out.update(rgb=img, native_hw=np.asarray(native, dtype=np.int64))
        for kind in kinds:
            out.update(self._resized_target(kind, rel, hw))
        return out if raw else self._named(view, out)

    def augment(self, m: SampleMeta, views: dict) -> dict:
        """The per-sample augmentation and the conversion to tensors: the panorama and its
        targets rolled by ``m.roll_cols`` columns (one copy each: roll, layout and dtype
        together), the tile and its targets warped by ``m.sat_warp``. Returns ``grd`` / ``sat``
        uint8 ``[3, H, W]`` (converted to float32 on the device: :mod:`geosem.data.images`),
        ``grd_native`` and the ``tgt_*`` tensors."""
        out = {"grd_native": views["grd_native"]} if "grd_native" in views else {}
        k = m.roll_cols
        if "grd" in views:
            out["grd"] = rolled(views["grd"], k, torch.uint8, hwc=True)
        for key, dtype in GRD_TARGET_DTYPES.items():
            if key in views:
                v = views[key]
                out[key] = rolled(v, k, dtype or torch.from_numpy(v[:0]).dtype)
        M = self._warp_M(m) if m.sat_warp is not None else None
        if "sat" in views:
            sat = views["sat"] if M is None else warp_tile(views["sat"], M, cv2.INTER_LINEAR)
            out["sat"] = chw(sat)  # uint8 [3, H, W]
        for key in ("tgt_sat_height", "tgt_sat_sem"):
            if key in views:
                arr = views[key].astype(np.float32, copy=False) if M is not None else views[key]
                if M is not None:
                    arr = np.ascontiguousarray(warp_tile(arr, M, cv2.INTER_LINEAR, channels_first=True))
                t = torch.from_numpy(arr)
                out[key] = t if key in BATCH_DTYPES else t.float()
        return out

    def to_sample(self, m: SampleMeta, views: dict) -> dict:
        """The sample dict of docs/contracts.md from :meth:`augment`'s tensors."""
        out = self._base_dict(m, views["grd"], views["sat"], views["grd_native"])
        out.update({k: v for k, v in views.items() if k.startswith("tgt_")})
        return out

    def _warp_M(self, m: SampleMeta) -> np.ndarray:
        return tile_warp_matrix(m.sat_warp, self.sat_hw[0], m.mpp_native * m.sat_native_px / self.sat_hw[0])

    def _base_dict(self, m: SampleMeta, grd, sat, grd_native) -> dict:
        K = torch.zeros(3, 3)
        if m.camera == "pinhole":
            from geosem.geometry import PinholeCamera

            cam = PinholeCamera(torch.as_tensor(m.K_native, dtype=torch.float32), *grd_native)
            K = cam.scaled(*self.grd_hw).K.float()
        canvas = SatelliteCanvas(m.sat_native_px, m.sat_native_px, m.mpp_native).resized(self.sat_hw[0])
        out = {
            "sample_id": m.sample_id,
            "city": m.city,
            "grd": grd,
            "sat": sat,
            "camera": m.camera,
            "K": K,
            "cam_height_m": torch.tensor(m.cam_height_m, dtype=torch.float32),
            "sat_mpp": torch.tensor(canvas.mpp, dtype=torch.float32),
            "gt_xy_m": torch.tensor(m.xy_m, dtype=torch.float32),
            "gt_yaw_deg": torch.tensor(m.yaw_deg, dtype=torch.float32),
            "gt_rowcol_px": torch.tensor(m.rowcol_native(), dtype=torch.float32),
            "sat_native_px": torch.tensor(m.sat_native_px, dtype=torch.int64),
            "grd_roll_cols": torch.tensor(m.roll_cols, dtype=torch.int64),
        }
        for k, v in m.extra.items():
            out[k] = torch.tensor(v, dtype=torch.float32)
        return out

    # ---- targets ------------------------------------------------------------------------
    def _read_target(self, kind: str, rel: str) -> dict:
        from geosem.data import targets

        try:
            foreign = bool(self.cfg.allow_foreign_targets)
            data = targets.read_target(self.targets_dir, kind, rel, expect_hash=None, allow_foreign=foreign)
        except FileNotFoundError as e:
            path = self.targets_dir / kind / Path(rel).with_suffix(".safetensors")
            raise DataError(
                f"missing {kind} target {path} (for image {rel}): produce it with "
                f"`geosem targets {kind} ...` (real data) or `geosem synth` (synthetic sets) [{e}]"
            ) from None
        return {k: (v.numpy() if torch.is_tensor(v) else np.asarray(v)) for k, v in data.items()}

    def _resized_target(self, kind: str, rel: str, hw: tuple[int, int]) -> dict[str, np.ndarray]:
        """The ``tgt_*`` arrays of one kind resized to the input size ``hw`` (unrolled, unwarped)."""
        if kind == "grd_depth":
            d = self._read_target("grd_depth", rel)
            valid = resize_map(d["valid"].astype(np.uint8, copy=False), hw, "nearest")
            depth = resize_map(d["depth_m"].astype(np.float32, copy=False), hw, "nearest")
            return {"tgt_grd_depth": depth * (valid > 0), "tgt_grd_depth_valid": valid > 0}
        if kind == "grd_sem":
            return {"tgt_grd_sem": resize_map(self._read_target(kind, rel)["probs"], hw, "area")}
        if kind == "sat_height":
            return {"tgt_sat_height": resize_map(self._read_target(kind, rel)["height"], hw, "area")}
        if kind == "sat_sem":
            return {"tgt_sat_sem": resize_map(self._read_target(kind, rel)["probs"], hw, "area")}
        raise ValueError(f"unknown target kind {kind!r}; known: {', '.join(TARGET_KINDS)}")


def _stack(vals: list[torch.Tensor], dtype: torch.dtype | None = None) -> torch.Tensor:
    """``torch.stack(vals).to(dtype)`` in one pass; in a DataLoader worker straight into shared
    memory (as torch's ``default_collate`` does), which saves the copy of the batch into shared
    memory on its way to the main process."""
    first = vals[0]
    if dtype is None or all(v.dtype == dtype for v in vals):
        if torch.utils.data.get_worker_info() is not None:
            return torch.utils.data.default_collate(vals)
        return torch.stack(vals)
    if any(v.shape != first.shape for v in vals):
        shapes = sorted({tuple(v.shape) for v in vals})
        raise RuntimeError(f"collate: items of shapes {shapes} cannot be stacked")
    shape = (len(vals), *first.shape)
    if torch.utils.data.get_worker_info() is not None:
        numel = math.prod(shape)
        storage = torch.empty(0, dtype=dtype)._typed_storage()._new_shared(numel, device=first.device)
        out = torch.empty(0, dtype=dtype).set_(storage).view(shape)
    else:
        out = torch.empty(shape, dtype=dtype)
    for i, v in enumerate(vals):
        out[i].copy_(v)
    return out


def collate(samples: list[dict]) -> dict:
    """Stack tensors along a new leading ``B`` (in the :data:`BATCH_DTYPES` dtype where one is
    given); strings (and other objects) become lists."""
    if not samples:
        raise ValueError("collate: empty batch")
    out = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        if torch.is_tensor(vals[0]):
            out[key] = _stack(vals, BATCH_DTYPES.get(key))
        elif isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out

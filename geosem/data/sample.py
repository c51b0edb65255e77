"""The shared part of every loader: sample metadata -> the sample dict of docs/contracts.md.

A dataset subclass indexes its label files and implements :meth:`CrossViewDataset.describe`
(everything about sample ``i`` except pixels: paths, pose, roll, tile warp). This class decodes
the images, applies the roll / tile warp, attaches the pseudo-targets and handles bad samples.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from geosem.data.io import DataError, read_rgb, resize_map, to_chw_float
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
        self.targets_dir = Path(cfg.targets_dir) if cfg.targets_dir else self.root / "targets"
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
        m = self.describe(i)
        grd, grd_native = read_rgb(self.root / m.grd_rel, self.grd_hw)
        sat = self._sat_image(m)
        if m.roll_cols:
            grd = np.roll(grd, -m.roll_cols, axis=1)
        out = self._base_dict(m, grd, sat, grd_native)
        self._attach_targets(out, m)
        return out

    def _sat_image(self, m: SampleMeta) -> np.ndarray:
        sat, native = read_rgb(self.root / m.sat_rel, self.sat_hw)
        if native[0] != native[1] or native[0] != m.sat_native_px:
            raise DataError(
                f"{self.root / m.sat_rel}: tile is {native[0]}x{native[1]}, expected a square "
                f"{m.sat_native_px}x{m.sat_native_px} tile"
            )
        if m.sat_warp is not None:
            sat = warp_tile(sat, self._warp_M(m), cv2.INTER_LINEAR)
        return sat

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
            "grd": to_chw_float(grd),
            "sat": to_chw_float(sat),
            "camera": m.camera,
            "K": K,
            "cam_height_m": torch.tensor(m.cam_height_m, dtype=torch.float32),
            "sat_mpp": torch.tensor(canvas.mpp, dtype=torch.float32),
            "gt_xy_m": torch.tensor(m.xy_m, dtype=torch.float32),
            "gt_yaw_deg": torch.tensor(m.yaw_deg, dtype=torch.float32),
            "gt_rowcol_px": torch.tensor(m.rowcol_native(), dtype=torch.float32),
            "sat_native_px": torch.tensor(m.sat_native_px, dtype=torch.int64),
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

    def _attach_targets(self, out: dict, m: SampleMeta) -> None:
        if "grd_depth" in self.need_targets:
            d = self._read_target("grd_depth", m.grd_rel)
            valid = resize_map(d["valid"].astype(np.uint8, copy=False), self.grd_hw, "nearest")
            depth = resize_map(d["depth_m"].astype(np.float32, copy=False), self.grd_hw, "nearest")
            depth = depth * (valid > 0)
            out["tgt_grd_depth"] = torch.from_numpy(self._roll(depth, m))
            out["tgt_grd_depth_valid"] = torch.from_numpy(self._roll(valid > 0, m))
        if "grd_sem" in self.need_targets:
            p = self._read_target("grd_sem", m.grd_rel)["probs"]
            out["tgt_grd_sem"] = torch.from_numpy(self._roll(resize_map(p, self.grd_hw, "area"), m))
        if "sat_height" in self.need_targets:
            h = self._read_target("sat_height", m.sat_rel)["height"]
            out["tgt_sat_height"] = torch.from_numpy(self._sat_map(h, m))
        if "sat_sem" in self.need_targets:
            p = self._read_target("sat_sem", m.sat_rel)["probs"]
            out["tgt_sat_sem"] = torch.from_numpy(self._sat_map(p, m))

    @staticmethod
    def _roll(arr: np.ndarray, m: SampleMeta) -> np.ndarray:
        return np.ascontiguousarray(np.roll(arr, -m.roll_cols, axis=-1)) if m.roll_cols else arr

    def _sat_map(self, arr: np.ndarray, m: SampleMeta) -> np.ndarray:
        arr = resize_map(arr, self.sat_hw, "area")
        if m.sat_warp is not None:
            arr = warp_tile(arr, self._warp_M(m), cv2.INTER_LINEAR, channels_first=True)
        return np.ascontiguousarray(arr)


def collate(samples: list[dict]) -> dict:
    """Stack tensors along a new leading ``B``; strings (and other objects) become lists."""
    if not samples:
        raise ValueError("collate: empty batch")
    out = {}
    for key in samples[0]:
        vals = [s[key] for s in samples]
        if torch.is_tensor(vals[0]):
            out[key] = torch.stack(vals)
        elif isinstance(vals[0], (int, float)) and not isinstance(vals[0], bool):
            out[key] = torch.tensor(vals)
        else:
            out[key] = vals
    return out

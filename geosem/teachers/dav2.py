"""Depth Anything V2 (transformers ``DepthAnythingForDepthEstimation``, local weights).

- Satellite tiles (``--view sat``) -> ``sat_height``: the affine-invariant disparity output is
  larger for surfaces nearer the (overhead) camera, so its per-tile min-max normalisation to
  [0, 1] is the paper's relative height (a constant output gives zeros). The raw output's
  percentiles (0, 5, 50, 95, 100) are stored with it.
- Pinhole ground images (``--view grd`` of KITTI) -> ``grd_depth``: disparity is turned into
  relative z-depth as ``1 / max(disparity / max(disparity), 1e-3)`` (its unknown shift is
  ignored: an approximation), into radial distance along each ray, and made metric with the
  camera height (1.65 m) by the rule of :mod:`geosem.teachers.scale`.
"""

from __future__ import annotations

import json

import numpy as np

from geosem.teachers.base import ImageMeta, TeacherOptions
from geosem.teachers.common import IMAGENET_MEAN, IMAGENET_STD, to_input
from geosem.teachers.scale import metric_depth, pinhole_rays, radial_from_disparity
from geosem.teachers.weights import check_hf_config, require_path, require_transformers, weights_sha256

DEFAULT_SAT_INPUT = [518, 518]
DEFAULT_PINHOLE_INPUT = [518, 1722]  # KITTI 375 x 1242 at a 518 shorter side, multiples of 14
PERCENTILES = (0.0, 5.0, 50.0, 95.0, 100.0)
WEIGHTS_HINT = ("download a Depth Anything V2 checkpoint in transformers format (e.g. "
                "depth-anything/Depth-Anything-V2-Large-hf) to a local folder and pass it as --weights")
VERSION = "dav2-v1 disparity->depth=1/max(d/max d,1e-3)"


def load_model(weights: str, device):
    """``DepthAnythingForDepthEstimation`` from a local folder, plus its normalisation."""
    require_transformers("dav2")
    folder = require_path(weights, "dav2", hint=WEIGHTS_HINT)
    check_hf_config(folder, "dav2", ("depth_anything",), WEIGHTS_HINT)
    from transformers import DepthAnythingForDepthEstimation

    model = DepthAnythingForDepthEstimation.from_pretrained(str(folder), local_files_only=True)
    mean, std = IMAGENET_MEAN, IMAGENET_STD
    pre = folder / "preprocessor_config.json"
    if pre.is_file():
        cfg = json.loads(pre.read_text(encoding="utf-8"))
        mean, std = cfg.get("image_mean", mean), cfg.get("image_std", std)
    return model.eval().to(device), tuple(mean), tuple(std)


def sat_height(raw: np.ndarray) -> dict[str, np.ndarray]:
    """``sat_height`` tensors of one tile's raw output ``[H, W]``."""
    raw = np.nan_to_num(raw.astype(np.float32))
    lo, hi = float(raw.min()), float(raw.max())
    height = (raw - lo) / (hi - lo) if hi > lo else np.zeros_like(raw)
    pct = np.percentile(raw, PERCENTILES).astype(np.float32)
    return {"height": np.clip(height, 0.0, 1.0).astype(np.float32), "raw_percentiles": pct}


class DAV2Teacher:
    name = "dav2"

    def __init__(self, opts: TeacherOptions):
        if opts.camera == "equirect":
            raise ValueError("teacher 'dav2' handles satellite tiles and pinhole ground images; for "
                             "panoramas use --teacher da2 (radial depth) ")
        self.opts = opts
        self.kinds = ("sat_height",) if opts.view == "sat" else ("grd_depth",)
        self.model, self.mean, self.std = load_model(opts.weights, opts.device)
        default = DEFAULT_SAT_INPUT if opts.view == "sat" else DEFAULT_PINHOLE_INPUT
        self.input_size = list(opts.input_size or default)
        patch = int(self.model.config.backbone_config.patch_size)
        if any(s % patch for s in self.input_size):
            raise ValueError(f"teacher 'dav2': --input-size {self.input_size} must be multiples of the "
                             f"patch size {patch}")
        self.sha = weights_sha256(opts.weights)

    def provenance(self):
        from geosem.data.targets import Provenance

        extra = {"view": self.opts.view}
        if self.opts.view == "grd":
            extra.update(max_depth_m=self.opts.max_depth_m, cam_height_m=self.opts.cam_height_m)
        return Provenance("depth-anything-v2", VERSION, self.input_size, self.sha, None, extra)

    def raw_output(self, image_rgb_uint8: np.ndarray) -> np.ndarray:
        """The model's disparity ``[h, w]`` at the input size."""
        import torch

        from devices import feature_region

        x = to_input(image_rgb_uint8, tuple(self.input_size), self.mean, self.std, self.opts.device)
        with torch.no_grad(), feature_region(self.opts.device):
            out = self.model(pixel_values=x).predicted_depth
        return out.float()[0].cpu().numpy()

    def predict(self, image_rgb_uint8: np.ndarray, meta: ImageMeta) -> dict[str, dict[str, np.ndarray]]:
        raw = self.raw_output(image_rgb_uint8)
        if self.opts.view == "sat":
            return {"sat_height": sat_height(raw)}
        if meta.K is None:
            raise ValueError(f"{meta.relpath}: a pinhole ground image needs intrinsics K (KITTI calib)")
        rays = self.pinhole_rays(meta.K, image_rgb_uint8.shape[:2], raw.shape)
        rel = radial_from_disparity(raw, rays)
        return {"grd_depth": metric_depth(rel, rays, self.opts.cam_height_m, self.opts.max_depth_m)}

    @staticmethod
    def pinhole_rays(K: np.ndarray, native_hw, out_hw) -> np.ndarray:
        import torch

        from geosem.geometry import PinholeCamera

        cam = PinholeCamera(torch.as_tensor(K, dtype=torch.float32), *native_hw).scaled(*out_hw)
        return pinhole_rays(cam.K.numpy(), *out_hw)


def build(opts: TeacherOptions) -> DAV2Teacher:
    return DAV2Teacher(opts)

"""DA^2 (SphereViT) radial distance of panoramas -> ``grd_depth`` (metric by the camera height).

DA^2 has no package. It is imported from a source folder the user supplies:

- ``--source DIR`` is put at the front of ``sys.path`` (for the official repository
  https://github.com/EnVision-Research/DA-2 this is ``<clone>/src``);
- ``--entry MODULE:ATTR`` names the model (default ``da2.model.spherevit:SphereViT``). ``ATTR``
  is either an ``nn.Module`` class, built as ``ATTR(config)`` with the ``config.json`` found with
  the weights (``ATTR()`` without one), or a factory function ``ATTR(weights_path) -> nn.Module``;
- ``--weights`` is a folder with ``config.json`` and ``*.safetensors`` (what ``save_pretrained``
  of the official ``PyTorchModelHubMixin`` model writes) or one weights file (``.safetensors``,
  or ``.pt``/``.pth`` read with ``weights_only=True``), loaded with ``strict=True``.

The model is called as ``model(images)`` with ``images`` float ``[1, 3, H, W]`` RGB in [0, 1] and
returns distance ``[1, H, W]`` (or ``[1, 1, H, W]``), scale-invariant and normalised per batch, so
it runs one panorama at a time. The metric scale follows :mod:`geosem.teachers.scale`.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np

from geosem.teachers.base import ImageMeta, TeacherOptions
from geosem.teachers.common import to_input
from geosem.teachers.scale import equirect_rays, metric_depth
from geosem.teachers.weights import require_path, weight_files, weights_sha256

DEFAULT_ENTRY = "da2.model.spherevit:SphereViT"
DEFAULT_INPUT = [546, 1092]  # the official SphereViT sphere size
SOURCE_HINT = ("clone https://github.com/EnVision-Research/DA-2 and pass --source <clone>/src "
               "(see docs/teachers.md)")
WEIGHTS_HINT = "download the DA-2 weights (config.json + model.safetensors) to a local folder"
VERSION = "da2-v1 scale=p95-drop/rows>0.55H/min32"


def load_entry(source: str, entry: str):
    """Import ``MODULE:ATTR`` from the ``source`` folder; clear errors when it is not there."""
    src = require_path(source, "da2", what="source", hint=SOURCE_HINT)
    module, sep, attr = entry.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"--entry {entry!r} must look like MODULE:ATTR, e.g. {DEFAULT_ENTRY}")
    if str(src) not in sys.path:
        sys.path.insert(0, str(src))
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"teacher 'da2': cannot import {module!r} from --source {src} ({e}); "
                          f"{SOURCE_HINT}, or set --entry") from e
    if not hasattr(mod, attr):
        raise ImportError(f"teacher 'da2': module {module!r} ({mod.__file__}) has no attribute {attr!r}; "
                          f"set --entry MODULE:ATTR")
    return getattr(mod, attr)


def _read_state_dict(path: Path) -> dict:
    import torch

    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    sd = torch.load(str(path), map_location="cpu", weights_only=True)
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    return sd


def _instantiate(obj, weights: Path):
    import torch

    if not (isinstance(obj, type) and issubclass(obj, torch.nn.Module)):
        return obj(str(weights))  # a factory
    cfg_path = (weights if weights.is_dir() else weights.parent) / "config.json"
    model = obj(json.loads(cfg_path.read_text(encoding="utf-8"))) if cfg_path.is_file() else obj()
    state: dict = {}
    files = [f for f in weight_files(weights) if f.suffix in (".safetensors", ".pt", ".pth")]
    for f in files:
        state.update(_read_state_dict(f))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"teacher 'da2': {weights} does not hold weights of {obj.__name__}: {e}") from None
    return model


class DA2Teacher:
    """Panorama -> ``{"grd_depth": {depth_m, valid, scale}}``."""

    name = "da2"
    kinds = ("grd_depth",)

    def __init__(self, opts: TeacherOptions):
        if opts.camera != "equirect" or opts.view != "grd":
            raise ValueError(f"teacher 'da2' is for panoramas (--view grd of vigor/dressd), got view "
                             f"{opts.view!r} with camera {opts.camera!r}; use --teacher dav2 for pinhole "
                             "ground images and satellite tiles")
        self.opts = opts
        self.entry = opts.entry or DEFAULT_ENTRY
        weights = require_path(opts.weights, "da2", hint=WEIGHTS_HINT)
        self.input_size = list(opts.input_size or DEFAULT_INPUT)
        self.model = _instantiate(load_entry(opts.source, self.entry), weights).eval().to(opts.device)
        self.sha = weights_sha256(weights)
        self._rays: dict[tuple[int, int], np.ndarray] = {}

    def provenance(self):
        from geosem.data.targets import Provenance

        extra = {"max_depth_m": self.opts.max_depth_m, "cam_height_m": self.opts.cam_height_m}
        return Provenance("da2-spherevit", f"{VERSION} entry={self.entry}", self.input_size, self.sha,
                          None, extra)

    def relative_depth(self, image_rgb_uint8: np.ndarray) -> np.ndarray:
        """Relative radial distance ``[h, w]`` at the input size."""
        import torch

        from devices import feature_region

        x = to_input(image_rgb_uint8, tuple(self.input_size), (0, 0, 0), (1, 1, 1), self.opts.device)
        with torch.no_grad(), feature_region(self.opts.device):
            out = self.model(x)
        out = out.float().reshape(out.shape[-2:]) if out.dim() > 2 else out.float()
        return out.cpu().numpy()

    def rays(self, h: int, w: int) -> np.ndarray:
        if (h, w) not in self._rays:
            self._rays[(h, w)] = equirect_rays(h, w)
        return self._rays[(h, w)]

    def predict(self, image_rgb_uint8: np.ndarray, meta: ImageMeta) -> dict[str, dict[str, np.ndarray]]:
        rel = self.relative_depth(image_rgb_uint8)
        rays = self.rays(*rel.shape)
        return {"grd_depth": metric_depth(rel, rays, self.opts.cam_height_m, self.opts.max_depth_m)}


def build(opts: TeacherOptions) -> DA2Teacher:
    return DA2Teacher(opts)

"""Feature cache of a frozen encoder (``model.encoder.cache: true``).

A frozen encoder computes the same features for the same image every epoch; the cache computes
them once per image and serves them from memory (and from disk across runs), so a training step
runs only the trainable parts. It lives inside the model's ``encode``, so training, validation,
evaluation and the diagnostic all use it and the loaders are unchanged.

**Keys.** An entry is keyed by the SHA-256 of the image's content (its exact bytes, dtype and
shape) under a folder named by the encoder: its class, ``reference()`` and a SHA-256 of its
weights. A changed image or changed encoder weights therefore never reads a stale entry: it
misses and is recomputed (the cache is "rebuilt when its inputs change", per image).

**Panorama rolls.** The unknown-orientation augmentation rolls a panorama by ``k`` input columns
(``batch["grd_roll_cols"]``; ``torch.roll(grd, -k, -1)``). The cache keys the *unrolled* image
(``torch.roll(grd, k, -1)``, exact: a roll is a permutation) and stores the features of the
``s = encoder.stride`` sub-column rolls ``o = 0 .. s-1``. With ``k = q s + o``, the features of the
rolled image are those of offset ``o`` rolled by ``q`` feature columns; this is exact for an
encoder that is equivariant to circular rolls by ``s`` pixels (``encoder.roll_equivariant``:
``cnn_circ``; tested against the uncached path in ``tests/test_feature_cache.py``), so every roll
of the paper's augmentation survives the cache. Tiles and pinhole images are stored once.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

CACHE_VERSION = "1"


def tensor_sha256(t: torch.Tensor) -> str:
    """SHA-256 of a tensor's dtype, shape and bytes (CPU copy)."""
    h = hashlib.sha256(f"{t.dtype}|{tuple(t.shape)}|".encode())
    h.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def encoder_key(encoder: torch.nn.Module) -> str:
    """Name of the encoder's cache folder: class, reference, stride and a hash of its weights."""
    h = hashlib.sha256()
    ref = encoder.reference() if hasattr(encoder, "reference") else {}
    h.update(json.dumps({"class": type(encoder).__name__, "ref": ref, "stride": int(encoder.stride),
                         "version": CACHE_VERSION}, sort_keys=True).encode())
    for name, t in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(tensor_sha256(t).encode())
    return f"{type(encoder).__name__.lower()}-{h.hexdigest()[:16]}"


class FeatureCache:
    """Memoised ``encoder(images, with_radial=True, wrap=...)`` per image; see the module doc."""

    def __init__(self, encoder: torch.nn.Module, root: str | os.PathLike, max_mem_bytes: int = 8 << 30,
                 write: bool = True) -> None:
        if getattr(encoder, "trainable", False):
            raise ValueError("model.encoder.cache needs a frozen encoder (model.encoder.trainable: false): "
                             "a trained encoder's features change every step")
        self.encoder = encoder
        self.dir = Path(root) / encoder_key(encoder)
        self.max_mem_bytes = int(max_mem_bytes)
        self.write = write
        self.mem: OrderedDict[str, dict[str, torch.Tensor]] = OrderedDict()
        self.mem_bytes = 0
        self.hits = self.misses = 0

    # ------------------------------------------------------------------ storage
    def _path(self, key: str) -> Path:
        return self.dir / key[:2] / f"{key}.safetensors"

    def _get(self, key: str) -> dict[str, torch.Tensor] | None:
        entry = self.mem.get(key)
        if entry is not None:
            self.mem.move_to_end(key)
            return entry
        path = self._path(key)
        if path.is_file():
            try:
                entry = load_file(str(path))
            except Exception:  # a damaged file (a kill mid-write is impossible: atomic) -> recompute
                return None
            self._remember(key, entry)
        return entry

    def _remember(self, key: str, entry: dict[str, torch.Tensor]) -> None:
        self.mem[key] = entry
        self.mem_bytes += sum(t.numel() * t.element_size() for t in entry.values())
        while self.mem_bytes > self.max_mem_bytes and len(self.mem) > 1:
            _, old = self.mem.popitem(last=False)
            self.mem_bytes -= sum(t.numel() * t.element_size() for t in old.values())

    def _put(self, key: str, entry: dict[str, torch.Tensor]) -> None:
        entry = {k: v.detach().float().cpu().contiguous() for k, v in entry.items()}
        self._remember(key, entry)
        if not self.write:
            return
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        save_file(entry, str(tmp), metadata={"version": CACHE_VERSION})
        os.replace(tmp, path)

    # ------------------------------------------------------------------ lookup
    def _compute(self, images: torch.Tensor, wrap: bool) -> dict[str, torch.Tensor]:
        out = self.encoder(images, True, wrap=wrap)
        entry = {"appearance": out["appearance"].float()}
        for i, r in enumerate(out["radial_feats"]):
            if r is not out["appearance"]:
                entry[f"radial_{i}"] = r.float()
        entry["n_radial"] = torch.tensor([len(out["radial_feats"])])
        return entry

    def features(self, images: torch.Tensor, with_radial: bool = True, wrap: bool = False,
                 rolls: torch.Tensor | None = None) -> dict[str, Any]:
        """``{"appearance", "radial_feats"}`` of ``images`` [B, 3, H, W] as the encoder would give
        them; ``rolls`` [B]: the columns each panorama was rolled by (``wrap`` only)."""
        s = int(self.encoder.stride)
        b = images.shape[0]
        k = [0] * b if rolls is None else [int(v) for v in torch.as_tensor(rolls).reshape(-1).tolist()]
        if wrap and any(k):
            if not getattr(self.encoder, "roll_equivariant", False):
                raise ValueError(f"model.encoder.cache with rolled panoramas needs a roll-equivariant "
                                 f"encoder (cnn_circ); '{type(self.encoder).__name__}' is not")
            if images.shape[-1] % s:
                raise ValueError(f"model.encoder.cache: panorama width {images.shape[-1]} is not a "
                                 f"multiple of the encoder stride {s} (set data.grd_size)")
        n_off = s if wrap else 1
        per, keys = [], []
        for i in range(b):
            img = torch.roll(images[i], k[i], -1) if (wrap and k[i]) else images[i]
            key = tensor_sha256(img) + ("w" if wrap else "")
            entry = self._get(key)
            if entry is None:
                self.misses += 1
                offs = torch.stack([torch.roll(img, -o, -1) for o in range(n_off)]) if wrap else img[None]
                entry = self._compute(offs, wrap)
                self._put(key, entry)
                entry = self.mem.get(key, entry)
            else:
                self.hits += 1
            per.append(entry)
            keys.append(key)
        dev = images.device

        def pick(name: str) -> torch.Tensor:
            rows = []
            for i, entry in enumerate(per):
                o, q = (k[i] % s, k[i] // s) if wrap else (0, 0)
                t = entry[name][o]
                rows.append(torch.roll(t, -q, -1) if q else t)
            return torch.stack(rows).to(dev)

        app = pick("appearance")
        n_r = int(per[0]["n_radial"][0]) if with_radial else 0
        radial = [pick(f"radial_{i}") if f"radial_{i}" in per[0] else app for i in range(n_r)]
        return {"appearance": app, "radial_feats": radial}

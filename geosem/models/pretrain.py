"""``geosem pretrain-encoder``: self-supervised pretraining of a frozen encoder (``cnn_circ``).

The paper's features come from a frozen DINOv2 that the localisation loss never trains. On the
synthetic benchmark that role is played by a small ``cnn_circ`` pretrained once, here, on the
**training cities only** (``data.train_cities``: every image is checked against them and the list
is recorded), with an objective that uses no label and none of the targets GeoSem supervises
(depth, heights, semantics): dense InfoNCE between two photometric augmentations of the same
image (colour gain / tint, brightness, contrast, gamma, blur, sensor noise, as the satellite
sensor differs from the ground camera), with a known geometric change between them — a roll by
whole feature columns for panoramas, a roll by whole cells and a random transpose for tiles — so each
feature cell's positive is the same place in the other view and every other sampled cell of the
batch is a negative.

Seeded and resumable: every step draws from a generator seeded by ``(seed, step)`` (no RNG state
to save); ``<out>/state.pt`` (weights + optimizer + step) is written atomically every
``--ckpt-every`` steps and picked up by a rerun; the result ``<out>/encoder.safetensors`` and
``<out>/pretrain.json`` (settings, image lists with their SHA-256, the loss curve) are the cache:
a rerun with the same settings and images does nothing. ``model.encoder.path=<out>`` loads it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

VERSION = "1"


# ----------------------------------------------------------------------------- images
def training_images(cfg) -> dict[str, list[str]]:
    """Unique ground and tile paths (relative to ``data.root``) of the training split; each
    one's city must be in ``data.train_cities`` (a ValueError otherwise)."""
    from geosem.train.build import build_dataset

    ds = build_dataset(cfg, "train")
    allowed = {str(c) for c in cfg.data.train_cities}
    grd, sat = set(), set()
    for i in range(len(ds)):
        m = ds.describe(i, np.random.default_rng(0))
        if m.city not in allowed:
            raise ValueError(f"pretraining image {m.grd_rel} is from {m.city}, "
                             f"not a training city {sorted(allowed)}")
        grd.add(m.grd_rel)
        sat.add(m.sat_rel)
    return {"grd": sorted(grd), "sat": sorted(sat)}


def _load(root: Path, rels: list[str], hw) -> tuple[torch.Tensor, list[str]]:
    from geosem.data.io import read_rgb

    imgs, shas = [], []
    for rel in rels:
        img, _ = read_rgb(root / rel, (int(hw[0]), int(hw[1])))
        imgs.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
        shas.append(hashlib.sha256((root / rel).read_bytes()).hexdigest())
    return torch.stack(imgs), shas


# ----------------------------------------------------------------------------- augmentation
def photometric(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random colour gain, brightness, contrast, gamma, blur and noise of ``x`` [B, 3, H, W] in [0, 1]."""
    b = x.shape[0]

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(b, *shape, generator=gen)

    x = x * u(0.8, 1.2, 3, 1, 1) * u(0.75, 1.25, 1, 1, 1)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * u(0.7, 1.3, 1, 1, 1) + mean
    x = x.clamp(1e-4, 1.0) ** u(0.7, 1.4, 1, 1, 1)
    sigma = float(u(0.1, 1.5, 1)[0])  # one blur per batch (a separable Gaussian)
    r = 2
    k = torch.exp(-0.5 * (torch.arange(-r, r + 1, dtype=torch.float32) / sigma) ** 2)
    k = (k / k.sum()).to(x)
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).repeat(3, 1, 1, 1), groups=3)
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).repeat(3, 1, 1, 1), groups=3)
    x = x + torch.randn(x.shape, generator=gen) * u(0.0, 0.04, 1, 1, 1)
    return x.clamp(0.0, 1.0)


class Head(nn.Module):
    """1x1 projection head of the contrastive objective (discarded after pretraining)."""

    def __init__(self, c: int, d: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(c, 128, 1), nn.GELU(), nn.Conv2d(128, d, 1))

    def forward(self, f: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(f), dim=1)


def dense_infonce(z1: torch.Tensor, z2: torch.Tensor, n: int, gen: torch.Generator,
                  tau: float = 0.1) -> torch.Tensor:
    """InfoNCE between corresponding cells of ``z1`` and ``z2`` [B, D, h, w] (aligned): ``n``
    random cells of the batch, each one's positive the same cell of the other view."""
    b, d, h, w = z1.shape
    idx = torch.randperm(b * h * w, generator=gen)[:n]
    a = z1.permute(0, 2, 3, 1).reshape(-1, d)[idx]
    p = z2.permute(0, 2, 3, 1).reshape(-1, d)[idx]
    logits = a @ p.t() / tau
    target = torch.arange(len(idx))
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target))


def step_loss(enc, head, grd: torch.Tensor, sat: torch.Tensor, gen: torch.Generator, cells: int = 512):
    """The objective on one batch of panoramas and tiles (uint8 [B, 3, H, W])."""
    s = int(enc.stride)
    g = grd.float() / 255.0
    q = torch.randint(0, g.shape[-1] // s, (1,), generator=gen).item()
    g1, g2 = photometric(g, gen), torch.roll(photometric(g, gen), -q * s, -1)
    z1 = head(enc(g1, False, wrap=True)["appearance"])
    z2 = torch.roll(head(enc(g2, False, wrap=True)["appearance"]), q, -1)  # back onto view 1's cells
    t = sat.float() / 255.0
    qr, qc = (int(v) for v in torch.randint(0, t.shape[-1] // s, (2,), generator=gen))
    tr = bool(torch.randint(0, 2, (1,), generator=gen))
    t2 = torch.roll(photometric(t, gen), (-qr * s, -qc * s), (-2, -1))  # cell (i, j) -> (i - qr, j - qc)
    t2 = t2.transpose(-2, -1) if tr else t2  # cell centres sit at 8 i: a transpose keeps them on cells
    y1 = head(enc(photometric(t, gen), False)["appearance"])
    y2 = head(enc(t2, False)["appearance"])
    y2 = torch.roll(y2.transpose(-2, -1) if tr else y2, (qr, qc), (-2, -1))
    return dense_infonce(z1, z2, cells, gen) + dense_infonce(y1, y2, cells, gen)


# ----------------------------------------------------------------------------- driver
def settings(cfg, args, images: dict[str, list[str]], shas: dict[str, list[str]]) -> dict[str, Any]:
    return {
        "version": VERSION, "encoder": "cnn_circ", "channels": int(cfg.model.encoder.channels),
        "steps": int(args.steps), "batch": int(args.batch), "lr": float(args.lr), "seed": int(args.seed),
        "grd_size": [int(v) for v in cfg.data.grd_size], "sat_size": [int(v) for v in cfg.data.sat_size],
        "train_cities": [str(c) for c in cfg.data.train_cities],
        "images_sha256": hashlib.sha256(json.dumps([images, shas], sort_keys=True).encode()).hexdigest(),
    }


def pretrain(cfg, out: Path, steps: int = 1500, batch: int = 16, lr: float = 1e-3, seed: int = 0,
             ckpt_every: int = 250, log=print) -> Path:
    """Pretrain (or resume, or find done) and return ``out / "encoder.safetensors"``."""
    from omegaconf import OmegaConf
    from safetensors.torch import save_file

    from geosem.models.encoders import build_encoder

    class A:  # the settings as argparse would give them
        pass

    args = A()
    args.steps, args.batch, args.lr, args.seed = steps, batch, lr, seed
    out.mkdir(parents=True, exist_ok=True)
    root = Path(str(cfg.data.root))
    images = training_images(cfg)
    grd, grd_sha = _load(root, images["grd"], cfg.data.grd_size)
    sat, sat_sha = _load(root, images["sat"], cfg.data.sat_size)
    shas = {"grd": grd_sha, "sat": sat_sha}
    want = settings(cfg, args, images, shas)
    meta_path, weights = out / "pretrain.json", out / "encoder.safetensors"
    if weights.is_file() and meta_path.is_file():
        done = json.loads(meta_path.read_text())
        if done.get("settings") == want:
            log(f"pretrain-encoder: {weights} is up to date (same settings and images); nothing to do")
            return weights
        log(f"pretrain-encoder: {meta_path} has other settings or images: pretraining again")
    ecfg = OmegaConf.merge(cfg.model.encoder, {"name": "cnn_circ", "trainable": True, "path": "",
                                               "init_seed": int(seed)})
    enc = build_encoder(ecfg)
    head = Head(enc.out_channels)
    torch.manual_seed(seed)
    head.apply(lambda m: m.reset_parameters() if isinstance(m, nn.Conv2d) else None)
    opt = torch.optim.Adam(list(enc.parameters()) + list(head.parameters()), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.5 * (1.0 + math.cos(math.pi * min(i, steps) / steps)))
    state_path, start, curve = out / "state.pt", 0, []
    if state_path.is_file():
        st = torch.load(state_path, weights_only=True)
        if st.get("settings") == json.dumps(want, sort_keys=True):
            enc.load_state_dict(st["enc"])
            head.load_state_dict(st["head"])
            opt.load_state_dict(st["opt"])
            sched.load_state_dict(st["sched"])
            start, curve = int(st["step"]), [float(v) for v in st["curve"]]
            log(f"pretrain-encoder: resuming at step {start} from {state_path}")
    t0 = time.perf_counter()
    enc.train()
    for step in range(start, steps):
        gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + step)
        gi = torch.randint(0, len(grd), (batch,), generator=gen)
        si = torch.randint(0, len(sat), (batch,), generator=gen)
        loss = step_loss(enc, head, grd[gi], sat[si], gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        curve.append(float(loss.detach()))
        if (step + 1) % 50 == 0 or step + 1 == steps:
            log(f"pretrain-encoder: step {step + 1}/{steps} loss {np.mean(curve[-50:]):.4f} "
                f"({time.perf_counter() - t0:.0f} s)")
        if (step + 1) % ckpt_every == 0 and step + 1 < steps:
            tmp = state_path.with_suffix(".tmp")
            torch.save({"settings": json.dumps(want, sort_keys=True), "enc": enc.state_dict(),
                        "head": head.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                        "step": step + 1, "curve": torch.tensor(curve)}, tmp)
            os.replace(tmp, state_path)
    tmp = weights.with_suffix(".tmp")
    save_file({k: v.contiguous() for k, v in enc.state_dict().items()}, str(tmp))
    os.replace(tmp, weights)
    meta = {"settings": want, "images": images, "images_sha256": shas, "loss_curve": curve,
            "seconds_this_run": round(time.perf_counter() - t0, 1)}
    tmp = meta_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    os.replace(tmp, meta_path)
    state_path.unlink(missing_ok=True)
    log(f"pretrain-encoder: wrote {weights} (use model.encoder.path={out})")
    return weights

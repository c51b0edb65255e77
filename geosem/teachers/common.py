"""Helpers shared by the teachers: image decoding, model input tensors, output resizing."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def read_rgb(path: str | Path) -> np.ndarray:
    """Decode an image file to ``uint8 [H, W, 3]`` RGB; a missing or undecodable file raises."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: image file not found")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ValueError(f"{p}: cannot decode the image (expected a readable PNG or JPEG file; "
                         f"{p.stat().st_size} bytes on disk)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def resize_rgb(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``uint8 [H, W, 3]`` -> ``[h, w, 3]`` (INTER_AREA shrinking, INTER_CUBIC enlarging)."""
    h, w = size
    if img.shape[:2] == (h, w):
        return img
    shrink = h * w < img.shape[0] * img.shape[1]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)


def to_input(img: np.ndarray, size: tuple[int, int], mean, std, device):
    """RGB ``uint8 [H, W, 3]`` -> normalised float32 ``[1, 3, h, w]`` on ``device``."""
    import torch

    x = resize_rgb(img, size).astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None].to(device)


def multiple_of(value: float, m: int) -> int:
    return max(m, int(round(value / m)) * m)


def fit_short_side(h: int, w: int, short: int, m: int) -> list[int]:
    """Keep the aspect ratio, shorter side ~``short``, both sides multiples of ``m``."""
    f = short / min(h, w)
    return [multiple_of(h * f, m), multiple_of(w * f, m)]


def resize_map(x: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """Resize ``[H, W]`` or ``[C, H, W]`` float maps (area when shrinking, linear otherwise)."""
    h, w = size
    if x.shape[-2:] == (h, w):
        return x
    interp = cv2.INTER_NEAREST if nearest else (
        cv2.INTER_AREA if h * w < x.shape[-2] * x.shape[-1] else cv2.INTER_LINEAR)
    if x.ndim == 2:
        return cv2.resize(x, (w, h), interpolation=interp)
    return np.stack([cv2.resize(c, (w, h), interpolation=interp) for c in x])


def resize_depth(depth_m: np.ndarray, valid: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, ...]:
    """Masked resize: invalid pixels never leak into valid ones; a pixel stays valid when at
    least half of its source area was valid."""
    if depth_m.shape == tuple(size):
        return depth_m, valid
    v = valid.astype(np.float32)
    num = resize_map(depth_m.astype(np.float32) * v, size)
    den = resize_map(v, size)
    ok = den >= 0.5
    out = np.where(ok, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    return out, ok.astype(np.uint8)


def resize_outputs(kind: str, tensors: dict[str, np.ndarray], size: tuple[int, int]) -> dict[str, np.ndarray]:
    """Bring one kind's tensors to the store size, in the cache's dtypes."""
    t = dict(tensors)
    if kind == "grd_depth":
        t["depth_m"], t["valid"] = resize_depth(t["depth_m"], t["valid"].astype(bool), size)
    elif kind == "sat_height":
        t["height"] = np.clip(resize_map(t["height"].astype(np.float32), size), 0.0, 1.0)
    else:
        t["probs"] = resize_map(t["probs"].astype(np.float32), size).astype(np.float16)
    return t

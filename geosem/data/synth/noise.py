"""Smooth value noise, shared by the city layout painter and the world renderer (below both)."""

from __future__ import annotations

import cv2
import numpy as np


def value_noise(shape: tuple[int, int], cell_px: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth noise in about [-1, 1] with features of ``cell_px`` raster cells."""
    gy, gx = max(2, int(shape[0] / cell_px) + 2), max(2, int(shape[1] / cell_px) + 2)
    coarse = rng.uniform(-1, 1, (gy, gx)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)

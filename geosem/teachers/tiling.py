"""Square tiles around a panorama with horizontal wrap, and their smooth blending back.

SAM3 takes square inputs, so a ``H x W`` panorama (``W = 2 H``) is cut into ``n`` square crops
of side ``H`` whose centres are spaced ``W / n`` columns apart around the full 360 degrees,
reading across the seam with circular indexing (column ``j`` and ``j + W`` are the same
direction). Each tile's ``[C, H, H]`` output is blended back with the weight
``sin^2(pi (t + 0.5) / H)`` of its local column ``t``: the weight falls smoothly to almost zero
at the tile borders, so the per-column weighted mean has no step where one tile ends, and the
seam at ``u = +-1`` is treated like any other column. ``n * H`` must exceed ``W`` (tiles
overlap); 6 tiles give every column 3 tiles.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def tile_columns(width: int, side: int, n_tiles: int, wrap: bool = True) -> list[np.ndarray]:
    """Column indices of every tile: ``n_tiles`` arrays of ``side`` entries.

    ``wrap``: centres spaced ``width / n_tiles`` around 360 degrees, indices taken mod ``width``
    (panoramas). Otherwise (a wide pinhole image) the tiles span ``[0, width)`` without wrapping.
    """
    if wrap and n_tiles * side <= width:
        raise ValueError(f"{n_tiles} square tiles of side {side} do not overlap around a {width}-column "
                         f"panorama; use more than {width // side} tiles")
    if not wrap:
        if side >= width:
            return [np.arange(width)]
        n = max(n_tiles, int(np.ceil(width / side)) + 1)
        return [np.arange(s, s + side) for s in np.linspace(0, width - side, n).round().astype(int)]
    out = []
    for i in range(n_tiles):
        centre = (i + 0.5) * width / n_tiles  # continuous column of the tile centre
        start = int(round(centre - side / 2))
        out.append(np.arange(start, start + side) % width)
    return out


def blend_weights(side: int) -> np.ndarray:
    """``[side]`` raised-cosine weights, positive, near zero at both borders."""
    t = np.arange(side, dtype=np.float64)
    return np.sin(np.pi * (t + 0.5) / side) ** 2


def split_tiles(pano: np.ndarray, n_tiles: int, wrap: bool = True) -> tuple[list, list]:
    """``[H, W, ...]`` image -> square crops ``[H, H, ...]`` and their column indices."""
    h, w = pano.shape[:2]
    cols = tile_columns(w, h, n_tiles, wrap)
    return [np.take(pano, c, axis=1) for c in cols], cols


def stitch_tiles(outputs: list[np.ndarray], cols: list[np.ndarray], width: int) -> np.ndarray:
    """Blend per-tile outputs ``[C, H, H]`` back into ``[C, H, W]`` (weighted mean per column)."""
    c, h, side = outputs[0].shape
    w_tile = blend_weights(side)
    acc = np.zeros((c, h, width), np.float64)
    wsum = np.zeros(width, np.float64)
    for out, col in zip(outputs, cols):
        np.add.at(acc, (slice(None), slice(None), col), out * w_tile)
        np.add.at(wsum, col, w_tile)
    return (acc / wsum).astype(np.float32)


def segment_panorama(pano: np.ndarray, segment: Callable[[np.ndarray], np.ndarray],
                     n_tiles: int, wrap: bool = True) -> np.ndarray:
    """Run ``segment`` (``[S, S, 3] -> [C, S, S]``) on every tile and stitch: ``[C, H, W]``."""
    tiles, cols = split_tiles(pano, n_tiles, wrap)
    return stitch_tiles([segment(t) for t in tiles], cols, pano.shape[1])

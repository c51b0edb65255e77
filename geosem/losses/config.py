"""Loss configuration (typed defaults; YAML overrides them)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

VCE_FRAMES = ("tile_centre", "camera")  # loss.vce_frame (geosem.losses.base)
DEPTH_TARGETS = ("histogram", "minpool_hat")  # loss.depth_target (functions: geosem.losses.geometry)
HEIGHT_TARGETS = ("paper", "camera_anchored")  # loss.height_target (geosem.losses.geometry)


@dataclass
class LossConfig:
    # valid values of the enumerated keys, checked when a config is loaded (geosem.config)
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "vce_frame": VCE_FRAMES, "depth_target": DEPTH_TARGETS, "height_target": HEIGHT_TARGETS}
    beta: float = 100.0  # InfoNCE weight: 100 unknown orientation, 1 known
    geometry: bool = True  # add L_geom (radial + height supervision)
    semantic: bool = True  # add L_semantic (shared head CE + JS)
    hard_negative: bool = True  # add L_HN (same-class hard negatives)
    lambda_g: float = 1.0  # weight of L_geom
    lambda_s: float = 1.0  # weight of L_semantic
    lambda_h: float = 1.0  # weight of L_HN
    vce_frame: str = "tile_centre"  # VCE virtual points: tile_centre (FG2, paper) | camera (non-paper)
    vce_points: int = 10  # virtual points per axis for VCE
    vce_extent_m: float = 2.5  # virtual points span [-extent, extent]^2
    depth_target: str = "histogram"  # per-cell ground depth target: histogram (default; the paper is
    # silent, our choice: soft histogram of the cell's pixel depths) | minpool_hat (the former default:
    # nearest pixel depth, two-bin hat); geosem/losses/geometry.py, docs/model.md
    height_target: str = "paper"  # paper (App. B.3: h in [0, 1] -> bin (n_z - 1) h, the tile minimum at
    # z_min) | camera_anchored (NON-PAPER: the ground under the camera at z = -cam_height, relative
    # heights scaled by height_span_m)
    height_span_m: float = 20.0  # camera_anchored (non-paper): metres per unit of normalised tile
    # height (20 m = z_max - z_min of the paper grid, the paper's own implicit scale)
    height_sigma_bins: float = 0.75  # Gaussian height target width (bins)
    height_eps: float = 1.0e-8  # epsilon of the height loss
    hn_topk: int = 32  # hard negatives per anchor
    hn_radius_cells: int = 1  # excluded Chebyshev radius around the positive
    hn_min_confidence: float = 0.5  # minimum class confidence of a candidate

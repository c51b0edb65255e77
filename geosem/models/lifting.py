"""Inverse lifting (paper eq. inverse-lifting): sample the ground feature map at the camera
projection of fixed metric 3-D queries ``q_ijk`` (``geosem.geometry.BEVGrid``, relative to
the camera).

All sampling grids are float32 and built once: per feature-map size for panoramas (cached),
per batch for pinhole cameras (they depend on ``K``). Panoramas wrap at the seam: the feature
map is padded circularly by one column on each side and ``u`` is remapped onto the padded map,
so a query just past the seam interpolates between the last and the first column (FG^2's public
code read zeros there). To keep memory bounded at paper size (1024 channels, 41x41x11) the
weighted height sum samples ``lift_chunk`` heights at a time (0 = auto: as many as keep one
chunk of ``F_3D`` under :data:`CHUNK_BUDGET` float32 elements, 256 MB) and, when there is more
than one chunk and gradients are needed, recomputes each chunk in backward instead of storing
``F_3D`` (``lift_checkpoint``). One chunk (the CPU configs, paper size at batch <= 3) is a
single ``grid_sample`` call: per-height calls cost about 5x more at small sizes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from geosem.geometry import BEVGrid, EquirectCamera, PinholeCamera
from geosem.geometry.cameras import wrap_u

CAMERAS = ("equirect", "pinhole")
CHUNK_BUDGET = 64 * 2**20  # float32 elements of F_3D per chunk in auto mode (256 MB)


@dataclass
class LiftGrid:
    """Where every query samples the (prepared) feature map."""

    grid: torch.Tensor  # [B, rows*n, n_z, 2] grid_sample coordinates, float32
    valid: torch.Tensor  # [B, rows, n, n_z] bool: the query projects into the image
    wrap: bool  # panorama: pad the map circularly by one column before sampling


def batch_camera(batch: dict) -> str:
    """The one camera model of a batch (``batch["camera"]``: a str or a list of str)."""
    cams = batch.get("camera", "equirect")
    cams = [cams] if isinstance(cams, str) else list(cams)
    kinds = sorted(set(cams))
    if len(kinds) != 1 or kinds[0] not in CAMERAS:
        raise ValueError(f"batch['camera'] must be one of {CAMERAS} for the whole batch, got {kinds}")
    return kinds[0]


class Lifter(nn.Module):
    """Projects the query grid into a ground feature map and samples it."""

    def __init__(self, grid: BEVGrid, chunk: int = 0, use_checkpoint: bool = True) -> None:
        super().__init__()
        if int(chunk) < 0:
            raise ValueError(f"model.lift_chunk must be >= 0 (0 = auto), got {chunk}")
        self.bev = grid
        self.chunk = int(chunk)
        self.use_checkpoint = bool(use_checkpoint)
        q = grid.queries()  # [rows, n, n_z, 3] ground frame, metres
        self.register_buffer("queries", q, persistent=False)
        self.register_buffer("radius", q.norm(dim=-1), persistent=False)  # [rows, n, n_z]
        self._pano_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    # ---------------------------------------------------------------- grids
    def grid_for(self, batch: dict, feat_hw: tuple[int, int], batch_size: int,
                 xy_scale: torch.Tensor | None = None) -> LiftGrid:
        """Where every query samples the map. ``xy_scale [B]`` (optional): per-sample factor on the
        queries' horizontal ``(x, y)`` (heights unchanged), for a grid whose metric extent follows
        each sample's tile (DenseFlow's ``model.denseflow.extent: tile``); such grids are not cached."""
        if xy_scale is not None:
            s = xy_scale.reshape(-1, 1, 1, 1, 1).to(self.queries)
            q = torch.cat([self.queries[None, ..., :2] * s, self.queries[None, ..., 2:].expand(
                len(s), -1, -1, -1, -1)], dim=-1)  # [B, n, n, n_z, 3]
            if batch_camera(batch) == "equirect":
                grid, valid = self._pano_project(q, feat_hw)
                return LiftGrid(grid, valid, True)
            return self._pinhole_grid(batch, feat_hw, q)
        if batch_camera(batch) == "equirect":
            grid, valid = self._pano_grid(feat_hw)
            return LiftGrid(grid.expand(batch_size, -1, -1, -1), valid.expand(batch_size, -1, -1, -1), True)
        return self._pinhole_grid(batch, feat_hw)

    def _pano_grid(self, feat_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        key = (feat_hw, self.queries.device)
        if key not in self._pano_cache:
            grid, valid = self._pano_project(self.queries[None].float(), feat_hw)
            self._pano_cache[key] = (grid.contiguous(), valid)
        return self._pano_cache[key]

    def _pano_project(self, q: torch.Tensor, feat_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Queries ``[B, rows, n, n_z, 3]`` -> padded-map grid ``[B, cells, n_z, 2]``, valid
        ``[B, rows, n, n_z]``."""
        b, cells, n_z = q.shape[0], self.bev.cells, self.bev.n_z
        uv, valid = EquirectCamera.project(q.float())
        w = feat_hw[1]
        u = wrap_u(uv[..., 0]) * w / (w + 2)  # onto the map padded by one column each side
        return torch.stack([u, uv[..., 1]], dim=-1).reshape(b, cells, n_z, 2), valid

    def _pinhole_grid(self, batch: dict, feat_hw: tuple[int, int], q: torch.Tensor | None = None) -> LiftGrid:
        K = batch.get("K")
        if K is None:
            raise ValueError("pinhole batches need batch['K'] [B, 3, 3] (intrinsics at the grd size)")
        img_h, img_w = batch["grd"].shape[-2:]
        cells, n_z = self.bev.cells, self.bev.n_z
        grids, valids = [], []
        for i, K_b in enumerate(K.float()):
            cam = PinholeCamera(K_b, int(img_h), int(img_w)).scaled(*feat_hw)
            uv, valid = cam.project((self.queries if q is None else q[i]).float())
            g = torch.where(valid[..., None], cam.to_normalised(uv), torch.full_like(uv, -3.0))
            grids.append(g.reshape(cells, n_z, 2))
            valids.append(valid)
        return LiftGrid(torch.stack(grids), torch.stack(valids), False)

    @staticmethod
    def reference_px(lg: LiftGrid, feat_hw: tuple[int, int]) -> torch.Tensor:
        """Where each query projects, in pixels ``(x, y)`` of the unpadded ``h x w`` feature map
        (pixel ``i`` covers ``[i, i + 1)``): ``[B, rows*n, n_z, 2]`` (invalid pinhole queries lie far
        outside the map). Undoes the panorama remap onto the padded map."""
        h, w = feat_hw
        u, v = lg.grid.unbind(-1)
        if lg.wrap:
            u = u * (w + 2) / w
        return torch.stack([(u + 1.0) * w / 2.0, (v + 1.0) * h / 2.0], dim=-1)

    # ------------------------------------------------------------- sampling
    @staticmethod
    def prepare(feat: torch.Tensor, lg: LiftGrid) -> torch.Tensor:
        """``[B, C, h, w]`` -> the map the grid addresses (``[B, C, h, w + 2]`` when wrapping)."""
        return F.pad(feat, (1, 1, 0, 0), mode="circular") if lg.wrap else feat

    @staticmethod
    def sample(fmap: torch.Tensor, grid: torch.Tensor, wrap: bool) -> torch.Tensor:
        """Prepared map ``[B, C, h, w']`` at ``grid [B, N, k, 2]`` -> ``[B, C, N, k]``."""
        pad = "border" if wrap else "zeros"
        return F.grid_sample(fmap, grid, mode="bilinear", padding_mode=pad, align_corners=False)

    def lift(self, feat: torch.Tensor, lg: LiftGrid) -> torch.Tensor:
        """``F_3D [B, C, rows, n, n_z]`` (zero where a query is invalid)."""
        out = self.sample(self.prepare(feat, lg), lg.grid, lg.wrap)
        b, c = out.shape[:2]
        out = out.reshape(b, c, *self.bev.shape, self.bev.n_z)
        return out * lg.valid[:, None].to(out.dtype)

    def _chunks(self, feat: torch.Tensor) -> list[tuple[int, int]]:
        n_z = self.bev.n_z
        per_height = feat.shape[0] * feat.shape[1] * self.bev.cells
        size = self.chunk or max(1, CHUNK_BUDGET // per_height)
        return [(k, min(k + size, n_z)) for k in range(0, n_z, size)]

    def _run(
        self, fn: Callable, *args: torch.Tensor, has_params: bool = False, many: bool = True
    ) -> torch.Tensor:
        needs = torch.is_grad_enabled() and (has_params or any(a.requires_grad for a in args))
        if self.use_checkpoint and needs and many:
            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def weighted_sum(self, feat: torch.Tensor, lg: LiftGrid, w: torch.Tensor) -> torch.Tensor:
        """Paper eq. height-aggregation: ``F_BEV = sum_k w_ijk F_3D(q_ijk)``: ``[B, C, rows, n]``.

        ``w`` ``[B, rows, n, n_z]``; invalid queries contribute nothing whatever their weight.
        """
        fmap = self.prepare(feat, lg)
        b = feat.shape[0]
        w_flat = (w * lg.valid.to(w.dtype)).reshape(b, self.bev.cells, self.bev.n_z)

        def part(fm: torch.Tensor, g: torch.Tensor, wk: torch.Tensor) -> torch.Tensor:
            return torch.einsum("bcnk,bnk->bcn", self.sample(fm, g, lg.wrap), wk)

        chunks = self._chunks(feat)
        out = sum(
            self._run(part, fmap, lg.grid[:, :, k0:k1], w_flat[:, :, k0:k1], many=len(chunks) > 1)
            for k0, k1 in chunks
        )
        return out.reshape(b, -1, *self.bev.shape)

    def map_heights(self, feat: torch.Tensor, lg: LiftGrid, fn: Callable) -> torch.Tensor:
        """``fn(F_chunk [B, C, N, kc], k0, k1) -> [B, N, kc]`` over height chunks: ``[B, rows, n, n_z]``."""
        fmap = self.prepare(feat, lg)
        outs = []
        chunks = self._chunks(feat)
        for k0, k1 in chunks:
            def part(fm: torch.Tensor, g: torch.Tensor, k0: int = k0, k1: int = k1) -> torch.Tensor:
                return fn(self.sample(fm, g, lg.wrap), k0, k1)

            grid = lg.grid[:, :, k0:k1]
            outs.append(self._run(part, fmap, grid, has_params=True, many=len(chunks) > 1))
        return torch.cat(outs, dim=-1).reshape(feat.shape[0], *self.bev.shape, self.bev.n_z)

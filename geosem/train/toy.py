"""Test doubles: a toy dataset and a toy model that obey ``docs/contracts.md``.

They exist so that the harness (loop, checkpoints, distribution, evaluation) can be tested in
seconds without the real data and model packages. Select them with ``data.dataset=toy`` and
``model.backend=toy``; nothing else in GeoSem uses them.

The toy task is learnable and analytic: the satellite tile shows a bright Gaussian blob at the
camera position, and every ground-image row is the stripe ``0.5 + 0.5 cos(2 pi j / W + yaw)``,
which is linear in ``(cos yaw, sin yaw)``. Each sample is a pure function of
``(seed, split, index, epoch)``, so a resumed run sees exactly the samples it would have seen.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from geosem.geometry import SE2, SatelliteCanvas

TOY_SIZES = {"train": 96, "val": 24, "test": 30}
SAT_PX = 16
GRD_HW = (4, 16)
SAT_MPP = 2.0  # 16 px * 2 m = a 32 m tile


class ToyDataset(torch.utils.data.Dataset):
    """``n`` deterministic samples; ``train`` varies per epoch (``set_epoch``), others do not."""

    def __init__(self, split: str, seed: int = 0, n: int | None = None):
        if split not in TOY_SIZES:
            raise ValueError(f"toy dataset: unknown split {split!r}; known: {', '.join(TOY_SIZES)}")
        self.split, self.seed, self.epoch = split, seed, 0
        self.n = TOY_SIZES[split] if n is None else n
        self.canvas = SatelliteCanvas(SAT_PX, SAT_PX, SAT_MPP)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch if self.split == "train" else 0

    def __len__(self) -> int:
        return self.n

    def _generator(self, index: int) -> torch.Generator:
        split_code = {"train": 1, "val": 2, "test": 3}[self.split]
        g = torch.Generator()
        g.manual_seed(((self.seed * 7919 + split_code) * 100003 + index) * 1009 + self.epoch)
        return g

    def __getitem__(self, index: int) -> dict:
        g = self._generator(index)
        xy = (torch.rand(2, generator=g) - 0.5) * 20.0  # metres, well inside the 32 m tile
        yaw = float((torch.rand((), generator=g) - 0.5) * 360.0)
        rowcol = self.canvas.to_pixels(xy[None])[0]
        rows = torch.arange(SAT_PX) + 0.5
        d2 = (rows[:, None] - rowcol[0]) ** 2 + (rows[None, :] - rowcol[1]) ** 2
        blob = torch.exp(-d2 / 4.0)
        sat = torch.stack([blob, 0.5 * blob, torch.full_like(blob, 0.2)])
        cols = torch.arange(GRD_HW[1]) * 2 * math.pi / GRD_HW[1]
        stripe = 0.5 + 0.5 * torch.cos(cols + math.radians(yaw))
        grd = stripe.expand(3, GRD_HW[0], GRD_HW[1]).clone()
        grd = (grd + 0.02 * torch.randn(grd.shape, generator=g)).clamp(0, 1)
        return {
            "sample_id": f"toy/{self.split}/{index:05d}", "city": "Toy", "grd": grd, "sat": sat,
            "camera": "equirect", "K": torch.zeros(3, 3), "cam_height_m": torch.tensor(2.5),
            "sat_mpp": torch.tensor(SAT_MPP), "gt_xy_m": xy.float(),
            "gt_yaw_deg": torch.tensor(yaw, dtype=torch.float32), "gt_rowcol_px": rowcol.float(),
            "sat_native_px": torch.tensor(SAT_PX),
        }


class ToyModel(nn.Module):
    """Soft-argmax over a satellite heat map for the position, linear yaw head on the stripes.

    A frozen 1x1 "encoder" runs in the BF16 feature region like the real frozen backbone;
    ``loss`` and ``predict_pose`` are meant to run in the FP32 region outside ``forward``.
    """

    def __init__(self, cfg=None):
        super().__init__()
        self.encoder = nn.Conv2d(3, 4, 1)
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        self.sat_head = nn.Conv2d(4, 1, 3, padding=1, bias=False)  # a bias cannot move a softmax
        self.yaw_head = nn.Linear(4 * GRD_HW[0] * GRD_HW[1], 2)
        self.canvas = SatelliteCanvas(SAT_PX, SAT_PX, SAT_MPP)

    def forward(self, batch: dict) -> dict:
        from devices import feature_region
        from geosem.data.images import unit_float

        with feature_region(batch["sat"].device):
            f_sat = self.encoder(unit_float(batch["sat"]))  # [B, 4, S, S]
            f_grd = self.encoder(unit_float(batch["grd"]))  # [B, 4, Hg, Wg]
        f_sat, f_grd = f_sat.float(), f_grd.float()
        heat = self.sat_head(f_sat)[:, 0]  # [B, S, S]
        yaw_cs = self.yaw_head(f_grd.flatten(1))  # [B, 2]
        return {"heat_logits": heat, "yaw_cs": yaw_cs}

    def _xy(self, pred: dict) -> torch.Tensor:
        b = pred["heat_logits"].shape[0]
        prob = pred["heat_logits"].flatten(1).softmax(-1).view(b, SAT_PX, SAT_PX)
        centres = (torch.arange(SAT_PX, device=prob.device) + 0.5).float()
        row = (prob.sum(2) * centres).sum(1)
        col = (prob.sum(1) * centres).sum(1)
        return self.canvas.to_metres(torch.stack([row, col], -1))  # [B, 2] east, north

    def loss(self, pred: dict, batch: dict) -> dict:
        xy = self._xy(pred)
        yaw = torch.deg2rad(batch["gt_yaw_deg"].float())
        target_cs = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
        from geosem.losses.reduce import sample_mean  # global-batch means, as the real objective's

        pos = sample_mean((xy - batch["gt_xy_m"].float()).norm(dim=-1))
        ori = sample_mean(((pred["yaw_cs"] - target_cs) ** 2).sum(-1))
        return {"pos": pos, "yaw": ori, "total": pos + ori}

    def predict_pose(self, pred: dict, batch: dict, ransac: bool = False, generator=None):
        xy = self._xy(pred)
        yaw = torch.rad2deg(torch.atan2(pred["yaw_cs"][:, 1], pred["yaw_cs"][:, 0]))
        ok = torch.isfinite(xy).all(-1) & torch.isfinite(yaw)
        return SE2.from_yaw_t(yaw, xy), ok

    def trainable_state_dict(self) -> dict:
        names = {n for n, p in self.named_parameters() if p.requires_grad}
        return {k: v for k, v in self.state_dict().items() if k in names}

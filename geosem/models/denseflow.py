"""DenseFlow (Song et al., NeurIPS 2023) as a GeoSem back end: ``model.backend: denseflow``.

Pipeline (``model.denseflow``; docs/model.md "DenseFlow" lists what was checked against DenseFlow's
public code, row by row):

1. ResNet18 features of both views (:class:`ResNetFeatures`: stem + layers 1-3, layer3 at stride 1
   as DenseFlow's, so stride 8; ``init: imagenet`` loads torchvision's ImageNet ResNet18 file from
   ``weights_path`` and refuses to build without it, ``init: random`` is the seeded init of the
   synthetic configs), one network per view, inside the BF16 feature region; ``input_norm``: what
   they do to the [0, 1] RGB batch (DenseFlow's: nothing).
2. The ground BEV under the fixed camera-height assumption: the ground feature map sampled at the
   ground-plane points ``(x, y, -camera_height_m)`` of the ``model.grid`` cells (the shared
   :class:`~geosem.models.lifting.Lifter` with one height), scaled per sample to the tile's cells
   with ``extent: tile`` (DenseFlow's) -> ``[B, C, n, n]``; the satellite map resized to ``n x n``
   cells covering the tile (``SatelliteCanvas.cell_centres_m(n)``).
3. RAFT-style estimation of the flow from every BEV cell to its satellite cell: one feature
   network (:class:`RefineNet`) for both maps, a context network on the BEV, all-pairs
   correlation, a ``corr_levels`` pooling pyramid, radius ``corr_radius`` lookups, ``iters``
   GRU updates predicting a flow increment, a confidence logit and (``upsample > 1``) RAFT's
   convex-upsampling mask. Flows are in satellite cell units, ``(col, row)`` order, relative to the
   identity cell ``(j, i)``; the upsampled flows in fine cells (pixels at paper size).
4. Pose: DenseFlow's confidence-weighted least squares (:func:`geosem.pose.procrustes.weighted_procrustes`
   with ``cov = c^2`` under ``pose_weighting: c2``) of the fine ground cell centres (metres) against
   the satellite metres the final upsampled flow points at; with ``ransac`` the shared RANSAC on
   the BEV cells' one-to-one correspondences.

Objective (:meth:`DenseFlow.loss`, DenseFlow's, at the upsampled resolution): the sequence loss over
the updates of the L1 flow error (satellite pixels) plus ``lambda_conf`` x the confidence term over
the projected cells (``loss_cells``), and from ``pose_start`` of training ``lambda_pose`` x the pose
term. GS-DenseFlow (``model.denseflow.geosem``) adds the B.6.3 lifting and GeoSem's terms. ``pred``
keys: ``flows [K, B, 2, n, n]``, ``flows_up [K, B, 2, f n, f n]``, ``conf_logits [K, B, 1, n, n]``,
``conf_logit [B, 1, n, n]``, ``desc_grd``/``desc_sat [B, D, n, n]`` (the L2-normalised correlated
features), ``match_logits [B, Ns, Ng]`` (level-0 correlation), ``valid_grd``, ``valid_sat [B, n, n]``,
``xy_grd [B, n*n, 2]`` with ``extent: tile`` (docs/contracts.md).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from geosem.data.images import unit_float
from geosem.geometry import SE2, BEVGrid
from geosem.models.batchnorm import proj_norm
from geosem.models.fg2 import GSFG2, _full_config, bev_grid, check_images
from geosem.models.heads import RadialVerticalWeights, SemanticHead
from geosem.models.lifting import Lifter
from geosem.models.radial import RadialHead
from geosem.models.regions import feature_region, fp32_region, to_fp32
from geosem.models.registry import BACKENDS
from geosem.pose.predict import require, sat_canvas, sat_cell_centres
from geosem.pose.procrustes import weighted_procrustes

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# model.denseflow.input_norm: what the ResNets do to the [0, 1] RGB batch. none: nothing (DenseFlow's
# loader: ToTensor with its Normalize commented out); imagenet: ImageNet mean / std
INPUT_NORMS = ("none", "imagenet")
# the torchvision ImageNet ResNet18 file (torchvision.models.ResNet18_Weights.IMAGENET1K_V1) that
# DenseFlow's torchvision.models.resnet18(pretrained=True) loads; model.denseflow.init: imagenet needs it
RESNET18_FILE = "resnet18-f37072fd.pth"
RESNET18_URL = "https://download.pytorch.org/models/resnet18-f37072fd.pth"


# ------------------------------------------------------------------ ResNet18 features
class BasicBlock(nn.Module):
    """ResNet BasicBlock (torchvision names: conv1 bn1 conv2 bn2 downsample.0/1); ``norm``: the
    BatchNorm class (``model.denseflow.norm``)."""

    def __init__(self, c_in: int, c_out: int, stride: int,
                 norm: type[nn.BatchNorm2d] = nn.BatchNorm2d) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = norm(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class ResNetFeatures(nn.Module):
    """ResNet18 stem + layer1..layer3: ``[B, 3, H, W] -> [B, widths[3], H/s, W/s]``, ``s = 8 *
    layer3_stride`` (DenseFlow's code: ``layer3_stride`` 1, stride 8; torchvision's layer3: 2).

    ``widths = [stem, layer1, layer2, layer3]`` (ResNet18: 64, 64, 128, 256). Parameter names
    follow torchvision, so its ``resnet18`` state dict (or timm's, same names) loads directly.
    """

    def __init__(self, widths: list[int], layer3_stride: int = 2,
                 norm: type[nn.BatchNorm2d] = nn.BatchNorm2d, input_norm: str = "imagenet") -> None:
        super().__init__()
        if input_norm not in INPUT_NORMS:
            raise ValueError(f"model.denseflow.input_norm: unknown {input_norm!r}; "
                             f"valid: {sorted(INPUT_NORMS)}")
        self.input_norm = input_norm
        if len(widths) != 4 or min(widths) < 1:
            raise ValueError(f"model.denseflow.widths: expected 4 positive widths, got {list(widths)}")
        if int(layer3_stride) not in (1, 2):
            raise ValueError(f"model.denseflow.layer3_stride: expected 1 or 2, got {layer3_stride}")
        self.layer3_stride = int(layer3_stride)
        w0, w1, w2, w3 = (int(w) for w in widths)
        self.conv1 = nn.Conv2d(3, w0, 7, 2, 3, bias=False)
        self.bn1 = norm(w0)
        self.layer1 = nn.Sequential(BasicBlock(w0, w1, 1, norm), BasicBlock(w1, w1, 1, norm))
        self.layer2 = nn.Sequential(BasicBlock(w1, w2, 2, norm), BasicBlock(w2, w2, 1, norm))
        self.layer3 = nn.Sequential(BasicBlock(w2, w3, self.layer3_stride, norm), BasicBlock(w3, w3, 1, norm))
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.out_channels = w3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: RGB in [0, 1]; normalised here, in the model's input path (``input_norm``)."""
        x = unit_float(x)  # uint8 from the loader: converted on the device
        if self.input_norm == "imagenet":
            x = (x - self.mean.to(x)) / self.std.to(x)
        x = F.max_pool2d(F.relu(self.bn1(self.conv1(x))), 3, 2, 1)
        return self.layer3(self.layer2(self.layer1(x)))

    def load_local(self, path: str) -> None:
        """Load a local torchvision/timm ResNet18 state dict (``fc`` / ``layer4`` ignored; with
        ``layer3_stride`` 1 ``layer3`` too: DenseFlow's stride-1 layer3 starts from its own init)."""
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"model.denseflow.weights_path: no file at {path}")
        state = torch.load(p, map_location="cpu", weights_only=True)
        state = state.get("state_dict", state)
        skip = ("fc.", "layer4.") if self.layer3_stride == 2 else ("fc.", "layer4.", "layer3.")
        state = {k.removeprefix("module."): v for k, v in state.items()
                 if not k.removeprefix("module.").startswith(skip)}
        missing, unexpected = self.load_state_dict(state, strict=False)
        if self.layer3_stride == 1:
            missing = [k for k in missing if not k.startswith("layer3.")]
        if missing or unexpected:
            raise ValueError(f"model.denseflow.weights_path {path}: not a ResNet18 state dict of these "
                             f"widths; missing {missing[:6]}, unexpected {unexpected[:6]}")


# ------------------------------------------------------------------ RAFT-style estimator
def correlation_pyramid(f_grd: torch.Tensor, f_sat: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """All-pairs correlation ``<f_grd[ij], f_sat[kl]> / sqrt(D)`` and its average-pooled levels.

    ``f_grd [B, D, n, n]``, ``f_sat [B, D, m, m]`` -> ``levels`` maps ``[B * n * n, 1, m_l, m_l]``.
    """
    b, d, n, _ = f_grd.shape
    m = f_sat.shape[-1]
    corr = torch.einsum("bdi,bdj->bij", f_grd.flatten(2), f_sat.flatten(2)) / d**0.5
    pyramid = [corr.reshape(b * n * n, 1, m, m)]
    for _ in range(levels - 1):
        if min(pyramid[-1].shape[-2:]) < 2:
            break
        pyramid.append(F.avg_pool2d(pyramid[-1], 2, stride=2))
    return pyramid


def lookup(pyramid: list[torch.Tensor], coords: torch.Tensor, radius: int) -> torch.Tensor:
    """Correlation at ``coords [B, 2, n, n]`` (sat cells, ``(col, row)``) + ``[-r, r]^2`` offsets,
    per level -> ``[B, levels * (2r+1)^2, n, n]`` (zero outside the tile)."""
    b, _, n, _ = coords.shape
    d = torch.arange(-radius, radius + 1, dtype=coords.dtype, device=coords.device)
    delta = torch.stack(torch.meshgrid(d, d, indexing="ij")[::-1], dim=-1).reshape(1, -1, 1, 2)
    centre = coords.permute(0, 2, 3, 1).reshape(b * n * n, 1, 1, 2)
    out = []
    for lvl, corr in enumerate(pyramid):
        h, w = corr.shape[-2:]
        xy = centre / 2**lvl + delta  # [B n n, (2r+1)^2, 1, 2]
        grid = torch.stack([2 * xy[..., 0] / max(w - 1, 1) - 1, 2 * xy[..., 1] / max(h - 1, 1) - 1], -1)
        s = F.grid_sample(corr, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        out.append(s.reshape(b, n, n, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


class ConvGRU(nn.Module):
    """3x3 convolutional GRU (``model.denseflow.gru: conv``; a lighter cell than RAFT's)."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        self.convz = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inp, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inp, hidden, 3, padding=1)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        hx = torch.cat([h, x], 1)
        z, r = torch.sigmoid(self.convz(hx)), torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


class SepConvGRU(nn.Module):
    """RAFT's separable GRU (``gru: sep``, DenseFlow's): a 1x5 update, then a 5x1 update."""

    def __init__(self, hidden: int, inp: int) -> None:
        super().__init__()
        self.horizontal = _GRUConvs(hidden, inp, (1, 5), (0, 2))
        self.vertical = _GRUConvs(hidden, inp, (5, 1), (2, 0))

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.vertical(self.horizontal(h, x), x)


class _GRUConvs(ConvGRU):
    """A :class:`ConvGRU` step with a ``kernel`` / ``padding`` of its own."""

    def __init__(self, hidden: int, inp: int, kernel: tuple[int, int], padding: tuple[int, int]) -> None:
        nn.Module.__init__(self)
        self.convz = nn.Conv2d(hidden + inp, hidden, kernel, padding=padding)
        self.convr = nn.Conv2d(hidden + inp, hidden, kernel, padding=padding)
        self.convq = nn.Conv2d(hidden + inp, hidden, kernel, padding=padding)


GRUS = {"sep": SepConvGRU, "conv": ConvGRU}


def no_bias_conv(c_in: int, c_out: int, kernel: int, padding: int) -> nn.Conv2d:
    """A convolution followed by an instance norm: no bias (it would cancel in the norm). Old
    checkpoints' bias of it is dropped at load (:func:`geosem.models.legacy.upgrade_legacy_weights`)."""
    conv = nn.Conv2d(c_in, c_out, kernel, padding=padding, bias=False)
    conv.cancelled_bias = "an instance norm follows, which subtracts a per-channel bias"
    return conv


class ResidualBlock(nn.Module):
    """RAFT's residual block (instance norm): ``relu(x + relu(n(conv(relu(n(conv(x)))))))``.

    The convolutions have no bias: the (affine-free) instance norm right after each subtracts the
    per-channel mean, so a bias would cancel exactly and its gradient be identically zero."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.conv1, self.conv2 = no_bias_conv(c, c, 3, padding=1), no_bias_conv(c, c, 3, padding=1)
        self.norm = nn.InstanceNorm2d(c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm(self.conv1(x)))
        return F.relu(x + F.relu(self.norm(self.conv2(y))))


class RefineNet(nn.Module):
    """DenseFlow's feature / context network on a feature map: 7x7 conv, instance norm, ReLU,
    ``blocks`` residual blocks (DenseFlow: 6), 1x1 conv to ``c_out``; ``blocks: 0`` -> one 1x1
    conv (a CPU shortcut). ``[B, c_in, h, w] -> [B, c_out, h, w]``."""

    def __init__(self, c_in: int, c_out: int, blocks: int) -> None:
        super().__init__()
        if blocks < 0:
            raise ValueError(f"model.denseflow.refine_blocks must be >= 0, got {blocks}")
        self.stem = None
        if blocks > 0:
            self.stem = nn.Sequential(no_bias_conv(c_in, c_in, 7, padding=3), nn.InstanceNorm2d(c_in),
                                      nn.ReLU(),
                                      *(ResidualBlock(c_in) for _ in range(blocks)))
        self.out = nn.Conv2d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(x if self.stem is None else self.stem(x))


class UpdateBlock(nn.Module):
    """RAFT's motion encoder (correlation + flow) -> GRU -> flow increment and confidence logit.

    Widths scale with ``hidden`` as RAFT's at 128: correlation 1x1 ``2h`` -> 3x3 ``3h/2``, flow
    7x7 ``h`` -> 3x3 ``h/2``, joint 3x3 ``h - 2`` (+ the flow); flow head ``h -> 2h -> 2``;
    DenseFlow's confidence head ``h -> 2h`` (ReLU) ``-> h/2 -> 1 -> 1`` (1x1), a logit.
    """

    def __init__(self, corr_ch: int, hidden: int, context: int, gru: str = "sep", upsample: int = 1) -> None:
        super().__init__()
        if gru not in GRUS:
            raise ValueError(f"model.denseflow.gru: unknown {gru!r}; valid: {sorted(GRUS)}")
        h = hidden
        self.enc_corr = nn.Sequential(nn.Conv2d(corr_ch, 2 * h, 1), nn.ReLU(),
                                      nn.Conv2d(2 * h, 3 * h // 2, 3, padding=1), nn.ReLU())
        self.enc_flow = nn.Sequential(nn.Conv2d(2, h, 7, padding=3), nn.ReLU(),
                                      nn.Conv2d(h, h // 2, 3, padding=1), nn.ReLU())
        self.enc_out = nn.Conv2d(3 * h // 2 + h // 2, h - 2, 3, padding=1)
        self.gru = GRUS[gru](h, h + context)
        self.flow_head = nn.Sequential(nn.Conv2d(h, 2 * h, 3, padding=1), nn.ReLU(),
                                       nn.Conv2d(2 * h, 2, 3, padding=1))
        self.conf_head = nn.Sequential(nn.Conv2d(h, 2 * h, 3, padding=1), nn.ReLU(),
                                       nn.Conv2d(2 * h, max(h // 2, 1), 3, padding=1),
                                       nn.Conv2d(max(h // 2, 1), 1, 3, padding=1), nn.Conv2d(1, 1, 1))
        self.mask_head = None  # RAFT's convex-upsampling mask: h -> 2h (ReLU) -> 9 f^2 (1x1)
        if int(upsample) > 1:
            f = int(upsample)
            self.mask_head = nn.Sequential(nn.Conv2d(h, 2 * h, 3, padding=1), nn.ReLU(),
                                           nn.Conv2d(2 * h, 9 * f * f, 1))

    def forward(self, h, ctx, corr, flow):
        """-> ``(h, delta_flow, conf_logit, mask)``; ``mask [B, 9 f^2, n, n]`` (RAFT's 0.25 scale) or None."""
        mo = torch.cat([self.enc_corr(corr), self.enc_flow(flow)], 1)
        mo = torch.cat([F.relu(self.enc_out(mo)), flow], 1)
        h = self.gru(h, torch.cat([ctx, mo], 1))
        mask = None if self.mask_head is None else 0.25 * self.mask_head(h)
        return h, self.flow_head(h), self.conf_head(h), mask


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, f: int) -> torch.Tensor:
    """RAFT's convex upsampling: ``flow [B, 2, n, n]`` (coarse-cell units), ``mask [B, 9 f^2, n, n]``
    -> ``[B, 2, f n, f n]`` in fine-cell units; fine cell ``(f i + a, f j + b)`` is the softmax(mask)
    -weighted mean of ``f x flow`` over the 3 x 3 coarse neighbours of ``(i, j)`` (zero-padded)."""
    b, c, n, m = flow.shape
    w = torch.softmax(mask.view(b, 1, 9, f, f, n, m), dim=2)
    nb = F.unfold(f * flow, [3, 3], padding=1).view(b, c, 9, 1, 1, n, m)
    up = (w * nb).sum(2)  # [B, 2, f, f, n, m]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, f * n, f * m)


def upsample_cells(x: torch.Tensor, size: int) -> torch.Tensor:
    """DenseFlow's ``upConf`` / mask upsampling: bilinear, ``align_corners=True``, ``[B, C, n, n]``
    -> ``[B, C, size, size]`` (identity at ``size == n``)."""
    if x.shape[-1] == size:
        return x
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=True)


# RAFT's update-block names (princeton-vl/RAFT core/update.py, kept by DenseFlow's op_flow/update.py)
# -> ours; DenseFlow's code loads raft-kitti.pth non-strictly, so these are the layers it initialises
RAFT_UPDATE_NAMES = {
    "encoder.convc1": "enc_corr.0", "encoder.convc2": "enc_corr.2", "encoder.convf1": "enc_flow.0",
    "encoder.convf2": "enc_flow.2", "encoder.conv": "enc_out",
    **{f"gru.conv{g}{i}": f"gru.{part}.conv{g}"
       for g in "zrq" for i, part in ((1, "horizontal"), (2, "vertical"))},
    "flow_head.conv1": "flow_head.0", "flow_head.conv2": "flow_head.2",
    "mask.0": "mask_head.0", "mask.2": "mask_head.2",
    # DenseFlow's own confidence head (in its checkpoints, not in raft-kitti.pth)
    "flow_conf.conv1": "conf_head.0", "flow_conf.conv2": "conf_head.2", "flow_conf.conv3": "conf_head.3",
    "flow_conf.conv4": "conf_head.4",
}


def load_raft_update(update: UpdateBlock, path: str) -> list[str]:
    """Load the update block of a local RAFT state dict (``raft-kitti.pth``: ``module.update_block.*``)
    into ``update``, as DenseFlow's ``load_state_dict(..., strict=False)`` does: every RAFT layer of
    ours that the file holds is loaded (a shape mismatch is an error naming the layer); the rest keep
    their init. Returns the names loaded. The feature / context encoders of RAFT are not DenseFlow's
    (``fnet1`` / ``cnet1`` are new networks) and are ignored."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"model.denseflow.raft_path: no file at {path}")
    state = torch.load(p, map_location="cpu", weights_only=True)
    state = state.get("state_dict", state)
    state = {k.removeprefix("module."): v for k, v in state.items()}
    own = update.state_dict()
    loaded: dict[str, torch.Tensor] = {}
    for theirs, ours in RAFT_UPDATE_NAMES.items():
        for leaf in ("weight", "bias"):
            key = f"update_block.{theirs}.{leaf}"
            if key not in state or f"{ours}.{leaf}" not in own:
                continue
            mine = tuple(own[f"{ours}.{leaf}"].shape)
            if tuple(state[key].shape) != mine:
                raise ValueError(f"model.denseflow.raft_path {path}: {key} is {tuple(state[key].shape)}, "
                                 f"ours update.{ours}.{leaf} is {mine} (RAFT's sizes: hidden_dim 128, "
                                 "context_dim 128, corr_levels 4, corr_radius 4, upsample 8)")
            loaded[f"{ours}.{leaf}"] = state[key]
    if not any(k.startswith("enc_corr.") for k in loaded):
        raise ValueError(f"model.denseflow.raft_path {path}: no RAFT update block in it (expected keys "
                         f"[module.]update_block.encoder.convc1.weight, ...)")
    update.load_state_dict(loaded, strict=False)
    return sorted(loaded)


# ------------------------------------------------------------------ geometry helpers
def identity_coords(b: int, n: int, device) -> torch.Tensor:
    """``[B, 2, n, n]``: cell ``(i, j)`` -> ``(col, row) = (j, i)``."""
    idx = torch.arange(n, dtype=torch.float32, device=device)
    rows, cols = torch.meshgrid(idx, idx, indexing="ij")
    return torch.stack([cols, rows])[None].expand(b, -1, -1, -1)


def flow_to_sat_metres(flow: torch.Tensor, batch: dict) -> torch.Tensor:
    """Satellite metres ``[B, n*n, 2]`` the flow ``[B, 2, n, n]`` of each BEV cell points at."""
    b, _, n, _ = flow.shape
    coords = (identity_coords(b, n, flow.device) + flow).flatten(2).transpose(1, 2)  # (col, row) cells
    canvas = sat_canvas(batch)
    row, col = coords[..., 1], coords[..., 0]
    px = torch.stack([(row + 0.5) * canvas.height / n, (col + 0.5) * canvas.width / n], -1)
    return canvas.to_metres(px)


def gt_flow(batch: dict, grid: BEVGrid, n_sat: int, device,
            xy_grd: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth flow ``[B, 2, n, n]`` (``T_gt`` maps each ground cell onto the tile) and
    ``on_tile [B, n, n]`` (its target lies inside the satellite cell grid). ``xy_grd [B, n*n, 2]``:
    the ground cell centres (default: ``grid``'s, ``n = grid.n``); ``n_sat == n`` for DenseFlow."""
    T_gt = SE2.from_yaw_t(require(batch, "gt_yaw_deg", "batch"), require(batch, "gt_xy_m", "batch"))
    T_gt = T_gt.to(device)
    b = len(T_gt)
    if xy_grd is None:
        xy_grd = grid.cell_centres_m().reshape(1, -1, 2).to(device).expand(b, -1, -1)
    n = math.isqrt(xy_grd.shape[1])
    rc = sat_canvas(batch).metres_to_cell(T_gt.apply(xy_grd), n_sat)  # [B, n*n, 2] (row, col)
    target = torch.stack([rc[..., 1], rc[..., 0]], 1).reshape(b, 2, n, n)
    on_tile = ((rc > -0.5) & (rc < n_sat - 0.5)).all(-1).reshape(b, n, n)
    return target - identity_coords(b, n, device), on_tile


def correlation_pred(pred: dict) -> dict:
    """``pred`` for :func:`geosem.pose.predict.match_context`: its logits are the level-0
    correlation (``match_logits``); the dual-softmax ``P`` it also forms (with a zero dustbin, as
    DenseFlow has none) is read neither by GeoSem's terms nor by ``geosem diagnose``."""
    return {**pred, "dustbin": pred["match_logits"].new_zeros(())}


def confidence_term(err: torch.Tensor, conf: torch.Tensor, mask: torch.Tensor,
                    slope: float) -> torch.Tensor:
    """DenseFlow's confidence loss, summed over the masked cells: ``c sigmoid(s z) + (1 - c)
    sigmoid(-s z)``, ``c = conf`` (a probability: the sigmoid of the confidence logit, upsampled with
    the flow), ``z = (e - mean e) / std e`` over the masked cells
    of the **global** batch (``err``, ``conf``, ``mask``: ``[B, n, n]``; the sums behind the
    mean and the unbiased std are all-reduced, differentiably, inside
    :func:`geosem.losses.reduce.global_batch`). Low where the confidence is high on cells of
    below-average error and low on the others."""
    from geosem.losses.reduce import summed

    m = mask.float()
    sums = summed(torch.stack([(err * m).sum(), (err.square() * m).sum(), m.sum()]))
    n = sums[2].clamp_min(2.0)
    mean = sums[0] / n
    std = ((sums[1] - n * mean.square()) / (n - 1)).clamp_min(1e-12).sqrt()  # finite gradient at 0
    z = (err - mean) / std
    c = conf
    return ((c * torch.sigmoid(slope * z) + (1 - c) * torch.sigmoid(-slope * z)) * m).sum()


# ------------------------------------------------------------------ the back end
@BACKENDS.register("denseflow")
class DenseFlow(nn.Module):
    """DenseFlow: ``DenseFlow(cfg.model, cfg)`` (module docstring)."""

    def __init__(self, cfg_model: Any, cfg: Any = None) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else _full_config(cfg_model)
        m, df = self.cfg.model, self.cfg.model.denseflow
        g = bev_grid(m.grid)
        self.grid = g
        h = float(df.camera_height_m)
        if h <= 0:
            raise ValueError(f"model.denseflow.camera_height_m must be > 0, got {h}")
        self.geosem = bool(df.geosem)
        self.extent = str(df.extent)
        self.up = int(df.upsample)
        if self.up < 1:
            raise ValueError(f"model.denseflow.upsample must be >= 1 (1 = no upsampling), got {df.upsample}")
        if self.geosem and self.extent == "tile":
            raise ValueError("model.denseflow.extent=tile needs a per-sample ground grid, which GeoSem's "
                             "geometry / semantic / hard-negative terms (model.denseflow.geosem=true) do not "
                             "take: set model.denseflow.extent=grid for GS-DenseFlow (docs/model.md)")
        lift_grid = g if self.geosem else dataclasses.replace(g, n_z=1, z_min=-h, z_max=-h)
        self.lifter = Lifter(lift_grid, m.lift_chunk, False)
        self.radial_max_m = float(m.radial_max_m)
        self.df = df
        with torch.random.fork_rng(devices=[]):  # seeded init of every layer, global RNG untouched
            torch.manual_seed(int(df.init_seed))
            self._build()
        self._load_init(df)
        self.bf16 = str(self.cfg.train.mixed_precision) == "bf16"
        if int(df.iters) < 1 or int(df.corr_levels) < 1 or int(df.corr_radius) < 0:
            raise ValueError(
                f"model.denseflow: need iters >= 1, corr_levels >= 1, corr_radius >= 0; got {df}"
            )

    def _load_init(self, df: Any) -> None:
        """``init: imagenet``: both ResNets from the local torchvision ImageNet ResNet18 file (required)
        and, with ``raft_path``, the update block from RAFT's KITTI weights (DenseFlow's
        ``raft-kitti.pth``); ``init: random``: the seeded init only (synthetic / CPU configs, tests)."""
        path = str(df.weights_path)
        if str(df.init) == "random":
            if str(df.raft_path):
                raise ValueError(f"model.denseflow.raft_path={df.raft_path} with model.denseflow.init="
                                 f"random: set init=imagenet to load the published initialisation")
            if path:
                raise ValueError(f"model.denseflow.weights_path={path} with model.denseflow.init=random: "
                                 f"set init=imagenet to load it, or weights_path='' for the random init")
            return
        if not path:
            raise ValueError(
                "model.denseflow.weights_path is empty: model.denseflow.init=imagenet (DenseFlow's ResNet18 "
                "layers start from ImageNet) needs torchvision's ImageNet ResNet18 state dict "
                f"{RESNET18_FILE} "
                f"(torchvision.models.ResNet18_Weights.IMAGENET1K_V1, {RESNET18_URL}) on a local disk: "
                f"model.denseflow.weights_path=/path/to/{RESNET18_FILE} (nothing is downloaded); "
                "model.denseflow.init=random trains from a seeded random init instead (not DenseFlow)")
        self.enc_grd.load_local(path)
        self.enc_sat.load_local(path)
        if str(df.raft_path):  # DenseFlow's code: raft-kitti.pth into the estimator, non-strictly
            load_raft_update(self.update, str(df.raft_path))

    def _build(self) -> None:
        """Both views' ResNets, the shared feature network, the context network, the update block."""
        df = self.df
        stride, norm, inorm = int(df.layer3_stride), proj_norm(str(df.norm)), str(df.input_norm)
        self.enc_grd = ResNetFeatures(list(df.widths), stride, norm, inorm)
        self.enc_sat = ResNetFeatures(list(df.widths), stride, norm, inorm)
        c, d, blocks = self.enc_grd.out_channels, int(df.feat_dim), int(df.refine_blocks)
        self.fnet = RefineNet(c, d, blocks)  # one network for both views (DenseFlow's fnet)
        self.cnet = RefineNet(c, int(df.hidden_dim) + int(df.context_dim), blocks)
        corr_ch = int(df.corr_levels) * (2 * int(df.corr_radius) + 1) ** 2
        self.update = UpdateBlock(corr_ch, int(df.hidden_dim), int(df.context_dim), str(df.gru), self.up)
        if self.geosem:  # GS-DenseFlow: GeoSem's radial head, vertical head and semantic head
            m = self.cfg.model
            self.radial = RadialHead([c], int(m.radial_hidden), int(m.radial_bins), float(m.radial_max_m))
            self.vertical = RadialVerticalWeights(m, c)
            self.semantic = SemanticHead(d, int(m.semantic_hidden), int(m.num_classes))

    def encode(self, net: ResNetFeatures, images: torch.Tensor) -> torch.Tensor:
        with feature_region(images.device, self.bf16):
            return net(images).float()

    # ------------------------------------------------------ ground cells
    def xy_scale(self, batch: dict) -> torch.Tensor | None:
        """``extent: tile``: per-sample factor ``[B]`` from ``model.grid``'s metres to the tile's (the
        outer cell centres at ``(W / 2 - W / 2n) mpp``); ``extent: grid``: None."""
        if self.extent != "tile":
            return None
        canvas = sat_canvas(batch)
        if canvas.height != canvas.width:
            raise ValueError(f"model.denseflow.extent=tile needs a square tile, "
                             f"got {canvas.height} x {canvas.width}")
        n = self.grid.n
        return canvas.mpp.reshape(-1) * canvas.width * (n - 1) / (2 * n) / self.grid.extent

    def ground_cells_m(self, batch: dict, n_cells: int, b: int, device) -> torch.Tensor:
        """Ground-frame metres of the centres of the BEV subdivided into ``n_cells x n_cells`` (``n`` or
        ``n * upsample``): ``[B, n_cells^2, 2]``. ``extent: tile``: the tile's cell centres (DenseFlow's
        BEV is the tile, ``n`` cells of ``W / n`` pixels); ``extent: grid``: ``model.grid``'s cells,
        each split into ``n_cells / n`` per side."""
        if self.extent == "tile":
            return sat_cell_centres(batch, n_cells).to(device)
        g, f = self.grid, n_cells // self.grid.n
        fine = BEVGrid(n_cells, g.extent + g.pitch / 2 - g.pitch / (2 * f), 1, 0.0, 0.0)
        return fine.cell_centres_m().reshape(1, -1, 2).to(device).expand(b, -1, -1)

    def ground_bev(self, feat: torch.Tensor, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Ground-plane BEV ``[B, C, n, n]`` and ``valid_grd [B, n, n]``."""
        lg = self.lifter.grid_for(batch, tuple(feat.shape[-2:]), feat.shape[0], self.xy_scale(batch))
        return self.lifter.lift(feat, lg)[..., 0], lg.valid[..., 0]

    def geosem_bev(self, feat: torch.Tensor, batch: dict) -> tuple[torch.Tensor, dict]:
        """GS-DenseFlow (B.6.3): the queries of ``model.grid``, ``j = ell v``,
        ``w = j / max(sum_k j, 1e-6)``; BEV ``[B, C, n, n]`` and the radial / weight keys."""
        lg = self.lifter.grid_for(batch, tuple(feat.shape[-2:]), feat.shape[0])
        # GSFG2.likelihood: the radial maps sampled at pi(q) -> ell (needs lifter, grid, radial_max_m)
        out = GSFG2.likelihood(self, self.radial([feat], wrap=lg.wrap), lg)
        v, j = self.vertical.parts(self.lifter, feat, lg, out["likelihood"])
        mass = j.sum(-1)
        w = j / mass.clamp_min(1e-6)[..., None]
        out.update(weights=w, height_weights=v, mass_grd=mass, valid_grd=lg.valid.any(dim=-1))
        return self.lifter.weighted_sum(feat, lg, w), out

    def estimate(self, bev: torch.Tensor, sat: torch.Tensor) -> dict[str, torch.Tensor]:
        """RAFT iterations: ``flows [K, B, 2, n, n]``, ``conf_logits [K, B, 1, n, n]``, with
        ``upsample > 1`` the convex-upsampled ``flows_up [K, B, 2, f n, f n]``, the level-0
        correlation ``match_logits [B, Ns, Ng]`` and the correlated features."""
        df = self.df
        f_grd, f_sat = self.fnet(bev), self.fnet(sat)
        pyramid = correlation_pyramid(f_grd, f_sat, int(df.corr_levels))
        h, ctx = torch.split(self.cnet(bev), [int(df.hidden_dim), int(df.context_dim)], 1)
        h, ctx = torch.tanh(h), F.relu(ctx)
        b, _, n, _ = bev.shape
        base = identity_coords(b, n, bev.device)
        flow = torch.zeros_like(base)
        flows, confs, ups = [], [], []
        for _ in range(int(df.iters)):
            corr = lookup(pyramid, (base + flow).detach(), int(df.corr_radius))
            h, delta, conf, mask = self.update(h, ctx, corr, flow.detach())
            flow = flow.detach() + delta  # RAFT: the coordinates are detached between updates
            flows.append(flow)
            confs.append(conf)
            if mask is not None:
                ups.append(convex_upsample(flow, mask, self.up))
        out = {"flows": torch.stack(flows), "conf_logits": torch.stack(confs), "conf_logit": conf,
               "desc_grd": F.normalize(f_grd, dim=1), "desc_sat": F.normalize(f_sat, dim=1),
               "match_logits": pyramid[0].reshape(b, n * n, -1).transpose(1, 2)}  # [B, Ns, Ng]
        if ups:
            out["flows_up"] = torch.stack(ups)
        if self.geosem:  # the semantic head on the maps RAFT correlates
            out["sem_logits_grd"], out["sem_logits_sat"] = self.semantic(f_grd), self.semantic(f_sat)
        return out

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        check_images(batch)
        f_grd, f_sat = self.encode(self.enc_grd, batch["grd"]), self.encode(self.enc_sat, batch["sat"])
        n = self.grid.n
        with fp32_region(f_grd.device):
            if self.geosem:
                bev, extra = self.geosem_bev(f_grd, batch)
            else:
                bev, valid_grd = self.ground_bev(f_grd, batch)
                extra = {"valid_grd": valid_grd}
            sat = F.interpolate(f_sat, size=(n, n), mode="bilinear", align_corners=False)
            pred = self.estimate(bev, sat)
            pred.update(extra)
            pred["valid_sat"] = torch.ones(bev.shape[0], n, n, dtype=torch.bool, device=bev.device)
            if self.extent == "tile":  # per-sample ground cells (geosem.pose.predict.match_context)
                pred["xy_grd"] = self.ground_cells_m(batch, n, bev.shape[0], bev.device)
        return pred

    # ------------------------------------------------------ loss and pose
    def confidence(self, pred: dict) -> torch.Tensor:
        """Procrustes weights ``[B, n*n]`` of the BEV cells: sigmoid confidence on valid ground cells
        (GS-DenseFlow: times the unnormalised geometric mass ``sum_k j``)."""
        return self.cell_confidence(pred, require(pred, "conf_logit", "pred")).flatten(1)

    def cell_confidence(self, pred: dict, conf_logit: torch.Tensor) -> torch.Tensor:
        """``[B, 1, n, n]``: ``sigmoid(conf_logit) * valid_grd`` (GS-DenseFlow: ``* mass_grd``), the
        masked confidence DenseFlow's RAFT returns (``delta_conf * mask``) before upsampling."""
        c = torch.sigmoid(conf_logit.float())
        if self.geosem:
            c = c * require(pred, "mass_grd", "pred").float()[:, None]
        return c * require(pred, "valid_grd", "pred")[:, None].float()

    def fine(self, pred: dict) -> tuple[torch.Tensor, int]:
        """The flows the losses and the pose fit read: ``flows_up`` (``upsample > 1``) or ``flows``, and
        their cells per side."""
        flows = pred["flows_up"] if "flows_up" in pred else require(pred, "flows", "pred")
        return flows, flows.shape[-1]

    def solve(self, pred: dict, batch: dict) -> tuple[SE2, torch.Tensor]:
        """DenseFlow's confidence-weighted least squares of the final (upsampled) flow:
        ``(T_sat_from_grd, ok [B])``. Weights: the masked cell confidence upsampled bilinearly to the
        flow's resolution; ``pose_weighting: c2`` weights the cross-covariance by their square."""
        flows, nf = self.fine(pred)
        flow = flows[-1].float()
        b = flow.shape[0]
        c = upsample_cells(self.cell_confidence(pred, require(pred, "conf_logit", "pred")), nf).flatten(1)
        xy_grd = self.ground_cells_m(batch, nf, b, flow.device)
        cov = c * c if str(self.df.pose_weighting) == "c2" else None
        return weighted_procrustes(xy_grd, flow_to_sat_metres(flow, batch), c, cov=cov)

    def loss(self, pred: dict, batch: dict) -> dict[str, torch.Tensor]:
        """DenseFlow's objective (docs/model.md "DenseFlow"): ``total = flow + lambda_conf * conf +
        lambda_pose * [progress >= pose_start] * pose`` (+ GeoSem's terms for GS-DenseFlow).

        At the resolution of the (upsampled) flow: ``flow`` / ``conf``: sums over the updates ``k`` of
        ``gamma^(K-1-k)`` x the mean L1 flow error per component (satellite-image pixels) over the
        loss cells / the mean of ``c z+ + (1-c) z-``, ``c`` the masked confidence of update ``k``
        upsampled, ``z+- = sigmoid(+-conf_slope * z)``, ``z`` the standardised per-cell error. Loss
        cells (``loss_cells``): ``projected`` (DenseFlow's): the cells inside the upsampled projection
        mask ``valid_grd``, whether or not their target lies on the tile; ``on_tile`` (non-paper):
        also their target on the tile. ``pose``: ``pose_loss`` l1 = mean ``|dx| + |dy|`` (pixels) +
        ``|dyaw|`` (deg) of :meth:`solve`; vce = the virtual correspondence error. ``progress``:
        ``batch['_progress']`` (the trainer's step / total steps; absent -> 1).
        """
        from geosem.losses.reduce import pooled_ratio

        pred = to_fp32(pred)
        flows, nf = self.fine(pred)
        df = self.df
        with fp32_region(flows.device):
            b = flows.shape[1]
            xy_grd = self.ground_cells_m(batch, nf, b, flows.device)
            target, on_tile = gt_flow(batch, self.grid, nf, flows.device, xy_grd)
            px_per_cell = sat_canvas(batch).width / nf  # flow errors in image pixels
            valid = require(pred, "valid_grd", "pred")[:, None].float()
            mask = upsample_cells(valid, nf)[:, 0] > 0  # DenseFlow: bilinear mask, any overlap counts
            if str(df.loss_cells) == "on_tile":
                mask = mask & on_tile
            confs = pred.get("conf_logits", pred["conf_logit"][None].expand(len(flows), -1, -1, -1, -1))
            k = flows.shape[0]
            flow_loss, conf_loss = flows.new_zeros(()), flows.new_zeros(())
            for i in range(k):
                w = float(df.gamma) ** (k - 1 - i)
                err = (flows[i] - target).abs().sum(1) * px_per_cell  # [B, nf, nf]
                flow_loss = flow_loss + w * pooled_ratio((err * mask).sum(), 2 * mask.sum())
                c = upsample_cells(self.cell_confidence(pred, confs[i]), nf)[:, 0]
                conf_loss = conf_loss + w * pooled_ratio(
                    confidence_term(err, c, mask, float(df.conf_slope)), mask.sum())
            T_hat, ok = self.solve(pred, batch)
            T_gt = SE2.from_yaw_t(batch["gt_yaw_deg"], batch["gt_xy_m"]).to(flows.device)
            pose = self.pose_term(T_hat, T_gt, ok, batch)
            on = float(float(batch.get("_progress", 1.0)) >= float(df.pose_start))
            total = flow_loss + float(df.lambda_conf) * conf_loss + on * float(df.lambda_pose) * pose
            out = {"flow": flow_loss, "conf": conf_loss, "pose": pose, "total": total}
            if self.geosem:
                terms, extra = self.geosem_terms(pred, batch, T_gt)
                out.update(terms, total=out["total"] + extra)
            return out

    def pose_term(self, T_hat: SE2, T_gt: SE2, ok: torch.Tensor, batch: dict) -> torch.Tensor:
        """``pose_loss`` l1 (DenseFlow's): mean over solved samples of ``|dx| + |dy|`` in satellite
        pixels plus the wrapped ``|dyaw|`` in degrees; vce: GeoSem's virtual correspondence error."""
        from geosem.losses.base import vce_loss
        from geosem.losses.reduce import pooled_ratio

        if str(self.df.pose_loss) == "vce":
            l = self.cfg.loss
            return vce_loss(T_hat, T_gt, ok, l.vce_points, l.vce_extent_m, l.vce_frame)
        mpp = sat_canvas(batch).mpp.reshape(-1, 1).to(T_hat.t.device)
        d_px = ((T_hat.t - T_gt.t).abs() / mpp).sum(-1)
        d_yaw = torch.remainder(T_hat.yaw_deg - T_gt.yaw_deg + 180.0, 360.0) - 180.0
        per = (d_px + d_yaw.abs()) * ok.float()
        return pooled_ratio(per.sum(), ok.float().sum())

    def geosem_terms(self, pred: dict, batch: dict, T_gt: SE2) -> tuple[dict, torch.Tensor]:
        """GeoSem's geometry, semantic and hard-negative terms (``geosem/losses/objective.py``) on
        the GS-DenseFlow keys, and their ``lambda_*``-weighted sum (added to DenseFlow's total)."""
        from geosem.losses.objective import _Lifted, geometry_terms, hard_negative_term, semantic_terms
        from geosem.pose.predict import match_context

        l = self.cfg.loss
        ctx = match_context(correlation_pred(pred), batch, self.cfg)
        out: dict[str, torch.Tensor] = {}
        total = pred["match_logits"].new_zeros(())
        if l.geometry:
            out.update(geometry_terms(pred, batch, ctx, T_gt, self.cfg))
            total = total + float(l.lambda_g) * out["geom"]
        lifted = _Lifted(batch, ctx) if (l.semantic or l.hard_negative) else None
        if l.semantic:
            out.update(semantic_terms(pred, ctx, lifted, T_gt))
            total = total + float(l.lambda_s) * out["semantic"]
        if l.hard_negative:
            out["hn"] = hard_negative_term(ctx, lifted, T_gt, self.cfg)
            total = total + float(l.lambda_h) * out["hn"]
        return out, total

    def predict_pose(self, pred: dict, batch: dict, ransac: bool, generator: torch.Generator | None = None):
        pred = to_fp32(pred)
        with fp32_region(pred["flows"].device), torch.no_grad():
            if not ransac:
                return self.solve(pred, batch)
            from geosem.pose.ransac import ransac_pose

            # on the BEV cells' final flow: the diagonal P of the upsampled flow (f n)^2 x (f n)^2 would
            # not fit (docs/model.md "DenseFlow")
            flow = pred["flows"][-1]
            b = flow.shape[0]
            xy_grd = self.ground_cells_m(batch, flow.shape[-1], b, flow.device)
            c = self.confidence(pred)
            P = torch.diag_embed(c / c.sum(-1, keepdim=True).clamp_min(1e-12))  # one-to-one matches
            e = self.cfg.eval
            return ransac_pose(
                P, flow_to_sat_metres(flow, batch), xy_grd, rounds=e.ransac_rounds,
                matches=e.ransac_matches, hypotheses=e.ransac_hypotheses, threshold_m=e.ransac_threshold_m,
                refine_iters=e.ransac_refine_iters, refine_threshold_m=e.ransac_refine_threshold_m,
                generator=generator, sampler=e.ransac_sampler, minimal_sets=e.ransac_minimal_sets,
                refine_mode=e.ransac_refine,
            )

    # ---------------------------------------------------------- checkpoints
    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor (both ResNets are trained, as in DenseFlow)."""
        return dict(self.state_dict())

    def load_trainable_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        expected = set(self.state_dict())
        missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
        if missing or unexpected:
            raise ValueError(
                f"checkpoint does not fit this model: missing {missing[:8]}, unexpected {unexpected[:8]}"
            )
        self.load_state_dict(state)

    def encoder_reference(self) -> dict[str, str]:
        return {"name": "resnet18_features", "path": str(self.df.weights_path), "trainable": "True"}

"""Model configuration (typed defaults; YAML overrides them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

# model.<section> read only by one back end (backend -> section): runs of the other back ends
# ignore it when a finished run or a checkpoint's config is compared with today's (a changed
# default of DenseFlow's settings does not invalidate an FG^2 run)
BACKEND_SECTIONS = {"denseflow": "denseflow", "viewbridge": "viewbridge"}
# model.proj_norm / model.denseflow.norm: BatchNorm statistics (classes: geosem.models.batchnorm.PROJ_NORMS)
PROJ_NORMS = ("global_batch", "per_process")


def foreign_backend_key(key: str, backend: str) -> bool:
    """Whether dotted ``key`` lies in the settings section of a back end other than ``backend``."""
    return any(
        b != backend and (key == f"model.{sec}" or key.startswith(f"model.{sec}."))
        for b, sec in BACKEND_SECTIONS.items()
    )


@dataclass
class EncoderConfig:
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"input_norm": ("fg2_unit", "imagenet")}
    name: str = "cnn_small"  # registered: dinov2 | cnn_small | cnn_circ | pointwise (tests / debugging)
    path: str = ""  # local folder with DINOv2 weights (from_pretrained, local files only)
    channels: int = 64  # output channels (1024 for DINOv2 ViT-L/14); checked against the encoder
    radial_blocks: list[int] = field(default_factory=lambda: [11, 23])  # DINOv2 blocks for the radial head
    input_norm: str = "imagenet"  # what the encoder's input path feeds the network (docs/model.md):
    # fg2_unit (FG2's code: the [0, 1] image as it is, no normalisation; the FG2-family paper configs)
    # | imagenet (ImageNet mean / std, the CNN encoders' usual input; non-paper for the FG2 family)
    trainable: bool = False  # train the encoder (CPU demos with cnn_small); False = frozen, eval mode
    init_seed: int = 0  # seed of the deterministic random init (cnn_small, pointwise, hf_config)
    hf_config: dict[str, Any] = field(default_factory=dict)  # dinov2: random-init Dinov2Config kwargs
    # instead of loading `path` (tests and benchmarks only; never downloads anything)
    cache: bool = False  # memoise the frozen encoder's features per image (geosem/models/featcache.py)
    cache_dir: str = "data_cache/features"  # where the feature cache lives (one folder per encoder)
    # cnn_circ: > 0 makes `geosem train` / `geosem demo` run `geosem pretrain-encoder` into `path`
    # first (this many steps on this config's training cities; cached: done once per settings)
    pretrain_steps: int = 0
    pretrain_batch: int = 8


@dataclass
class GridConfig:
    n: int = 41  # BEV cells per axis
    extent: float = 35.5  # metres: cell centres span [-extent, extent]
    n_z: int = 11  # query heights
    z_min: float = -10.0  # lowest query height relative to the camera (m)
    z_max: float = 10.0  # highest query height (m)
    front_only: bool = False  # only the n // 2 + 1 rows in front of the camera (y >= 0; FG2's KITTI
    # grid for a front camera, geosem.geometry.BEVGrid); needs an odd n


@dataclass
class ModelConfig:
    # valid values of the enumerated keys, checked when a config is loaded (geosem.config); the
    # registered components (backend, lifting, ...) are checked through geosem.models.registry
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"proj_norm": PROJ_NORMS}
    backend: str = "fg2"  # registered back end
    lifting: str = "sample"  # sample (single sampling + height mode + planar blocks: GS-FG2, Sem, Geo)
    # | fg2_cross_attention (FG2's learned BEV queries + deformable attention blocks: FG2-dagger)
    projector: str = "fg2"  # descriptor projection of both views: fg2 (FG2's, paper B.6.1)
    # | mlp (the light per-cell MLP, non-paper)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    height_mode: str = "radial"  # radial (paper: Geo-/GS-FG2, w = l) | learned_softmax (FG2-dagger) |
    # radial_vertical (GS-ViewBridge, w = v l, backend viewbridge) |
    # uniform (Sem-FG2) | radial_normalised (NON-PAPER) | learned_radial_gate (NON-PAPER); docs/model.md
    radial_norm_floor: float = 0.01  # radial_normalised (non-paper): w = l / max(sum_k l, floor)
    radial_gate_floor: float = 0.01  # learned_radial_gate (non-paper): w = s (l + floor) / sum_k (...)
    radial_bins: int = 64  # radial distribution bins
    radial_max_m: float = 35.0  # radial bins span [0, radial_max_m]
    planar_blocks: int = 6  # planar self-attention / FFN blocks
    planar_heads: int = 4  # attention heads of the planar blocks
    planar_dim: int = 128  # width of the planar blocks
    descriptor_dim: int = 128  # descriptor width
    semantic_hidden: int = 64  # semantic head hidden width
    num_classes: int = 3  # paved, building, vegetation
    temperature: float = 0.1  # matching score temperature
    dustbin_init: float = 1.0  # initial dustbin logit
    num_correspondences: int = 1024  # correspondences sampled for the pose solver
    radial_head: bool = False  # also build the radial head when height_mode is not radial
    radial_hidden: int = 128  # width of the radial (surface + depth-bin) head
    vertical_hidden: int = 64  # width of the learned_softmax per-query height head
    planar_ffn_ratio: float = 4.0  # FFN width / planar_dim
    sat_hidden: int = 256  # hidden width of the satellite projector MLP (projector: mlp)
    fg2_blocks: int = 6  # fg2_cross_attention: self-attn / cross-attn / FFN blocks (FG2: 6)
    fg2_heads: int = 8  # fg2_cross_attention: deformable attention heads (FG2: 8)
    fg2_points: int = 4  # fg2_cross_attention: sampling points per head and reference (FG2: 4)
    fg2_ffn_ratio: float = 1.0  # fg2_cross_attention: FFN width / C (FG2: FFN(1024, 1024) -> 1.0)
    fg2_dropout: float = 0.1  # fg2_cross_attention: dropout on the attention outputs (mmcv's 0.1)
    proj_dims: list[int] = field(default_factory=lambda: [512, 256, 128])  # fg2 projector: conv block
    # widths; the last is the attention width (FG2: 512, 256, 128)
    proj_attn_layers: int = 3  # fg2 projector: linear-attention layers (FG2: 3)
    proj_attn_heads: int = 8  # fg2 projector: heads of those layers (FG2: 8)
    proj_norm: str = "global_batch"  # fg2 projector BatchNorm statistics: global_batch (over all
    # processes: the single-device semantics of the paper's global batch 24) | per_process (FG2's
    # public code: each device's shard, not the global batch); docs/model.md
    refiner_hidden: int = 8  # viewbridge: width of the SimRefiner's local convolutions
    refiner_scale: float = 0.1  # viewbridge: initial scale of the SimRefiner residual
    dustbin_hidden: int = 64  # viewbridge: hidden width of the adaptive dustbin head
    lift_chunk: int = 0  # query heights sampled (or cross-attended) per chunk; 0 = auto (<= 256 MB fp32)
    lift_checkpoint: bool = True  # recompute chunks in backward instead of storing F_3D / the reads
    denseflow: DenseFlowConfig = field(default_factory=lambda: DenseFlowConfig())  # backend: denseflow
    viewbridge: ViewBridgeConfig = field(default_factory=lambda: ViewBridgeConfig())  # backend: viewbridge


@dataclass
class DenseFlowConfig:
    """``model.backend: denseflow`` (DenseFlow, Song et al. NeurIPS 2023; docs/model.md). Defaults:
    DenseFlow's VIGOR code (zexianghui/DenseFlow_localization, checked in docs/model.md)."""

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "gru": ("sep", "conv"), "pose_loss": ("l1", "vce"), "norm": PROJ_NORMS,
        "init": ("imagenet", "random"), "input_norm": ("none", "imagenet"), "extent": ("tile", "grid"),
        "loss_cells": ("projected", "on_tile"),
        "pose_weighting": ("c2", "c")}
    widths: list[int] = field(default_factory=lambda: [64, 64, 128, 256])  # ResNet18 stem, layer1-3
    layer3_stride: int = 1  # DenseFlow: a stride-1 layer3 (features at stride 8); 2 = torchvision's
    norm: str = "global_batch"  # the ResNets' BatchNorm: global_batch (statistics over all processes,
    # process-count invariant; geosem.models.batchnorm) | per_process (nn.BatchNorm2d: DenseFlow's code)
    init: str = "imagenet"  # imagenet: both ResNets from weights_path, torchvision's ImageNet ResNet18
    # (resnet18-f37072fd.pth; required, a clear error without it: DenseFlow's code) | random: seeded
    # random init only (the synthetic / CPU configs and tests; not DenseFlow)
    weights_path: str = ""  # init imagenet: local torchvision- or timm-format ResNet18 state dict
    # (with layer3_stride 1 its layer3 is not loaded: DenseFlow's own stride-1 layer3 starts from init)
    raft_path: str = ""  # init imagenet, optional: a local RAFT state dict (DenseFlow's
    # op_flow/raft-kitti.pth) whose update block (motion encoder, GRU, flow head, upsampling mask)
    # DenseFlow's code loads non-strictly; "" = those layers from the seeded init (differs from theirs)
    init_seed: int = 0  # seed of the random init (every layer not loaded from weights_path, raft_path)
    input_norm: str = "none"  # what the ResNets do to the [0, 1] RGB input: none (DenseFlow's loader:
    # ToTensor, its Normalize commented out) | imagenet (ImageNet mean / std)
    extent: str = "tile"  # tile: the n x n BEV covers each sample's satellite tile (cells of W/n pixels,
    # the metric extent from the sample's sat_mpp: DenseFlow's) | grid: model.grid.extent for every
    # sample (GS-DenseFlow: GeoSem's metric query grid, which its geometry / semantic terms need)
    upsample: int = 8  # RAFT's convex upsampling of the flow by this factor (mask head; the flow /
    # confidence losses and the pose fit at n * upsample cells per side: DenseFlow 8 -> 512 px); 1 = none
    loss_cells: str = "projected"  # cells of the flow / confidence losses: projected (every cell of the
    # upsampled projection mask valid_grd: DenseFlow's) | on_tile (also its target on the tile; non-paper)
    pose_weighting: str = "c2"  # least squares: c2 (centroids by c, cross-covariance by c^2: DenseFlow's
    # Least_Squares_weight) | c (ordinary weighted Procrustes, c both times)
    camera_height_m: float = 2.0  # fixed camera height of the ground-plane projection (DenseFlow VIGOR: 2 m)
    feat_dim: int = 256  # correlated feature width (DenseFlow fnet: 256)
    refine_blocks: int = 6  # residual blocks of the fnet / cnet (DenseFlow: 6); 0 = a 1x1 conv (CPU)
    hidden_dim: int = 128  # GRU hidden width (RAFT: 128)
    context_dim: int = 128  # context width (RAFT: 128)
    gru: str = "sep"  # sep: RAFT's separable 1x5 / 5x1 GRU (DenseFlow's) | conv: one 3x3 GRU (lighter)
    corr_levels: int = 4  # correlation pyramid levels (DenseFlow: 4)
    corr_radius: int = 4  # lookup radius per level (DenseFlow: 4)
    iters: int = 12  # GRU updates (DenseFlow: 12)
    gamma: float = 0.8  # sequence-loss decay over the updates (DenseFlow: 0.8)
    lambda_conf: float = 100.0  # weight of the confidence term (DenseFlow: 100)
    conf_slope: float = 0.05  # slope of the confidence term's sigmoid of the standardised error
    pose_loss: str = "l1"  # l1: DenseFlow's |dx|+|dy| (px) + |dyaw| (deg) | vce: GeoSem's VCE (non-paper)
    lambda_pose: float = 500.0  # weight of the pose term (DenseFlow: 50 x coefficient 10 = 500)
    pose_start: float = 0.625  # fraction of training before which the pose term is off (DenseFlow:
    # epoch 25 of 40; train.protocol denseflow also restarts the optimiser there); 0 = from the first step
    geosem: bool = False  # GS-DenseFlow (paper App. B.6.3): model.grid heights, radial x vertical
    # j = ell v, w = j / max(sum_k j, 1e-6), mass sum_k j weighting the pose confidence, semantic head
    # on the correlated maps, hard negatives from the level-0 correlation (loss.* switches, lambda_*)


@dataclass
class ViewBridgeConfig:
    """``model.backend: viewbridge``: which model, and ViewBridge's Surface Model (docs/model.md)."""

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"variant": ("gs_viewbridge", "viewbridge")}
    variant: str = "gs_viewbridge"  # gs_viewbridge (paper App. B.6.2: lifting sample, height_mode
    # radial_vertical) | viewbridge (ViewBridge as published, arXiv 2508.10716, our reconstruction:
    # lifting viewbridge_cross_attention, height_mode learned_softmax, the Surface Model)
    surface_samples: int = 16  # Surface Model: points read along each camera-to-cell ray
    surface_margin_m: float = 0.5  # Surface Model: occlusion depth (m) at which visibility is 1/2
    surface_temperature_m: float = 0.25  # Surface Model: softness T (m), vis = sigmoid((margin - d) / T)

"""Model configuration (typed defaults; YAML overrides them)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class EncoderConfig:
    name: str = "cnn_small"  # registered encoder: dinov2 | cnn_small
    path: str = ""  # local folder with DINOv2 weights (from_pretrained, local files only)
    channels: int = 64  # output channels (1024 for DINOv2 ViT-L/14)
    radial_blocks: list[int] = field(default_factory=lambda: [11, 23])  # DINOv2 blocks for the radial head
    imagenet_norm: bool = True  # ImageNet mean/std normalisation of inputs


@dataclass
class GridConfig:
    n: int = 41  # BEV cells per axis
    extent: float = 35.5  # metres: cell centres span [-extent, extent]
    n_z: int = 11  # query heights
    z_min: float = -10.0  # lowest query height relative to the camera (m)
    z_max: float = 10.0  # highest query height (m)


@dataclass
class ModelConfig:
    backend: str = "fg2"  # registered back end
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    height_mode: str = "radial"  # learned_softmax (FG2-dagger) | uniform (Sem-FG2) | radial (w = l)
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

"""Tiny model configurations and random batches for tests and benchmarks (no downloads)."""

from __future__ import annotations

import torch

# reference.md section 8: keeps blocks 11 / 23 meaningful; 70x140 -> 5x10 tokens
TINY_DINOV2 = dict(
    hidden_size=32, num_hidden_layers=24, num_attention_heads=2, intermediate_size=64,
    patch_size=14, image_size=518,
)

# ground / satellite input sizes per encoder that give small feature maps
TINY_SIZES = {
    "dinov2": ((70, 140), (42, 42)), "cnn_small": ((32, 64), (32, 32)), "pointwise": ((16, 32), (16, 16)),
    "cnn_circ": ((32, 64), (32, 32)), "oracle_sem": ((32, 64), (32, 32)),
}


def tiny_overrides(encoder: str = "cnn_small", mode: str = "radial", **extra) -> list[str]:
    """``key=value`` overrides of a small model: 9x9x3 grid, one 32-wide planar block, the light
    (``mlp``) projector; ``model.projector=fg2`` / ``model.lifting=fg2_cross_attention`` get one
    2-head block and 16-8 wide projector blocks."""
    channels = TINY_DINOV2["hidden_size"] if encoder == "dinov2" else 16
    items = {
        "model.encoder.name": encoder, "model.encoder.channels": channels, "model.height_mode": mode,
        "model.grid.n": 9, "model.grid.n_z": 3, "model.planar_blocks": 1, "model.planar_dim": 32,
        "model.planar_heads": 2, "model.descriptor_dim": 16, "model.radial_bins": 8,
        "model.radial_hidden": 16, "model.vertical_hidden": 8, "model.sat_hidden": 16,
        "model.semantic_hidden": 8, "model.projector": "mlp", "model.fg2_blocks": 1, "model.fg2_heads": 2,
        "model.fg2_points": 2, "model.proj_dims": "[16, 8]", "model.proj_attn_layers": 1,
        "model.proj_attn_heads": 2,
    }
    if encoder == "dinov2":
        items["model.encoder.hf_config"] = "{" + ", ".join(f"{k}: {v}" for k, v in TINY_DINOV2.items()) + "}"
    items.update(extra)
    return [f"{k}={v}" for k, v in items.items()]


def tiny_config(encoder: str = "cnn_small", mode: str = "radial", **extra):
    from geosem.config import load_config

    return load_config(overrides=tiny_overrides(encoder, mode, **extra))


def random_batch(
    b: int, grd_hw: tuple[int, int], sat_hw: tuple[int, int], camera: str = "equirect", seed: int = 0
) -> dict:
    """A batch with the image keys the model reads (contract names); pinhole gets a centred K."""
    gen = torch.Generator().manual_seed(seed)
    hg, wg = grd_hw
    K = torch.zeros(b, 3, 3)
    if camera == "pinhole":
        f = wg / 2.0
        K[:] = torch.tensor([[f, 0.0, (wg - 1) / 2.0], [0.0, f, (hg - 1) / 2.0], [0.0, 0.0, 1.0]])
    return {
        "grd": torch.rand(b, 3, hg, wg, generator=gen),
        "sat": torch.rand(b, 3, *sat_hw, generator=gen),
        "camera": [camera] * b,
        "K": K,
        "sat_mpp": torch.full((b,), 0.5),
        "cam_height_m": torch.full((b,), 2.5),
    }


def random_targets(batch: dict, grd_hw: tuple[int, int], sat_hw: tuple[int, int], seed: int = 0) -> dict:
    """``batch`` plus random pose labels and every teacher target the GS objective reads."""
    gen = torch.Generator().manual_seed(seed)
    b = batch["grd"].shape[0]

    def rand(*shape):
        return torch.rand(*shape, generator=gen)

    batch["gt_xy_m"] = rand(b, 2) * 4 - 2
    batch["gt_yaw_deg"] = rand(b) * 360 - 180
    batch["tgt_grd_depth"] = rand(b, *grd_hw) * 30 + 1
    batch["tgt_grd_depth_valid"] = rand(b, *grd_hw) > 0.3
    batch["tgt_sat_height"] = rand(b, *sat_hw)
    batch["tgt_grd_sem"] = torch.softmax(torch.randn(b, 3, *grd_hw, generator=gen), 1) * 0.9
    batch["tgt_sat_sem"] = torch.softmax(torch.randn(b, 3, *sat_hw, generator=gen), 1)
    return batch

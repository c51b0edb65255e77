"""Tiny randomly initialised teachers saved to disk, for tests and CPU benchmarks.

They go through the real loading paths (``--weights`` folders written with ``save_pretrained``,
a DA^2-like module in a ``--source`` folder); their outputs are meaningless. Configurations
from ``/work/shared/notes/reference.md`` section 8 (build offline with transformers 5.27).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

PROMPT_WORDS = ["[PAD]", "[UNK]", "<s>", "</s>", "road", "sidewalk", "pavement", "parking", "lot",
                "building", "house", "roof", "tree", "grass", "vegetation"]

FAKE_DA2 = textwrap.dedent('''
    import torch

    class SphereViT(torch.nn.Module):
        """A DA^2-like stand-in: images [B, 3, H, W] in [0, 1] -> distance [B, H, W] (P98 = 1)."""

        def __init__(self, config):
            super().__init__()
            self.gain = float(config["gain"])
            self.conv = torch.nn.Conv2d(3, 1, 3, padding=1)

        def forward(self, images):
            d = torch.exp(self.gain * self.conv(images))[:, 0].float()
            return d / torch.quantile(d.flatten(1), 0.98, dim=1)[:, None, None]
''')


def save_tiny_dav2(path: str | Path, seed: int = 0) -> Path:
    """A 4-block, 32-channel Depth Anything V2 (``depth_anything``) folder."""
    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            out_indices=[1, 2, 3, 4], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                              neck_hidden_sizes=[8, 16, 32, 32], fusion_hidden_size=16)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(path)
    return Path(path)


def _sam3_config(image_size: int):
    from transformers import Sam3Config
    from transformers.models.sam3.configuration_sam3 import Sam3VisionConfig, Sam3ViTConfig

    vit = Sam3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                        image_size=image_size, patch_size=14, window_size=8, global_attn_indexes=[0, 1])
    n = image_size // 14
    vis = Sam3VisionConfig(backbone_config=vit, fpn_hidden_size=32, scale_factors=[2.0, 1.0],
                           backbone_feature_sizes=[[2 * n, 2 * n], [n, n]])
    small = dict(hidden_size=32, num_layers=1, num_attention_heads=2, intermediate_size=64)
    text = dict(vocab_size=1000, hidden_size=32, intermediate_size=64, projection_dim=32, num_hidden_layers=1,
                num_attention_heads=2, max_position_embeddings=32, bos_token_id=2, eos_token_id=3,
                pad_token_id=0)
    return Sam3Config(vision_config=vis, text_config=text, geometry_encoder_config=small,
                      detr_encoder_config=small, detr_decoder_config=dict(small, num_queries=5),
                      mask_decoder_config=dict(hidden_size=32, num_upsampling_stages=2,
                                               num_attention_heads=2))


def save_tiny_sam3(path: str | Path, image_size: int = 224, seed: int = 0) -> Path:
    """A 2-block SAM3 with a word-level tokenizer of the default prompt words."""
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Sam3Model

    torch.manual_seed(seed)
    Sam3Model(_sam3_config(image_size)).save_pretrained(path)
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(PROMPT_WORDS)}, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]").save_pretrained(path)
    return Path(path)


def save_fake_da2(root: str | Path, seed: int = 0) -> tuple[Path, Path]:
    """``(source, weights)``: ``<root>/src/da2/model/spherevit.py`` and ``<root>/weights``."""
    import torch
    from safetensors.torch import save_file

    root = Path(root)
    src = root / "src"
    (src / "da2" / "model").mkdir(parents=True, exist_ok=True)
    (src / "da2" / "__init__.py").write_text("")
    (src / "da2" / "model" / "__init__.py").write_text("")
    (src / "da2" / "model" / "spherevit.py").write_text(FAKE_DA2)
    weights = root / "weights"
    weights.mkdir(exist_ok=True)
    (weights / "config.json").write_text(json.dumps({"gain": 0.5}))
    torch.manual_seed(seed)
    conv = torch.nn.Conv2d(3, 1, 3, padding=1)
    save_file({f"conv.{k}": v.contiguous() for k, v in conv.state_dict().items()},
              str(weights / "model.safetensors"))
    return src, weights

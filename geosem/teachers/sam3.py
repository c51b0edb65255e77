"""SAM3 text-prompted semantics (transformers >= 5 ``Sam3Model``, local weights) -> ``*_sem``.

Classes, in channel order: paved, building, vegetation (``CLASSES``); each has a list of text
prompts (``DEFAULT_PROMPTS``, or ``--prompts FILE.yaml`` with exactly these three keys).

Combination rule, per square image: for prompt ``p`` and instance (query) ``q`` with mask logits
``m_pq`` (at SAM3's mask resolution), instance logit ``l_pq`` and presence logit ``r_p``,

    P_c = max over prompts p of class c and instances q of sigmoid(m_pq) * sigmoid(l_pq) * sigmoid(r_p)

then, where ``sum_c P_c > 1``, ``P`` is divided by that sum (so ``sum_c P_c <= 1``; the rest is
sky / other). The three maps are bilinearly upsampled from the mask resolution to the image.
Panoramas are cut into overlapping square tiles around 360 degrees and stitched back
(:mod:`geosem.teachers.tiling`); wide pinhole images (KITTI) into overlapping square tiles
across their width (no wrap); satellite tiles are segmented whole.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from geosem.teachers.base import ImageMeta, TeacherOptions
from geosem.teachers.common import resize_rgb, to_input
from geosem.teachers.tiling import segment_panorama
from geosem.teachers.weights import check_hf_config, require_path, require_transformers, weights_sha256

CLASSES = ("paved", "building", "vegetation")
DEFAULT_PROMPTS = {
    "paved": ["road", "sidewalk", "pavement", "parking lot"],
    "building": ["building", "house", "roof"],
    "vegetation": ["tree", "grass", "vegetation"],
}
WEIGHTS_HINT = ("download the SAM3 checkpoint in transformers format (facebook/sam3: config.json, "
                "model.safetensors, tokenizer files) to a local folder and pass it as --weights")
VERSION = "sam3-v1 P=max(sig(mask)*sig(logit)*sig(presence)) sum<=1"


def load_prompts(path: str | None) -> dict[str, list[str]]:
    """Prompts per class from a YAML file (``{paved: [...], building: [...], vegetation: [...]}``)."""
    if not path:
        return {k: list(v) for k, v in DEFAULT_PROMPTS.items()}
    import yaml

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--prompts {p}: file not found (expected YAML with keys {list(CLASSES)})")
    data = yaml.safe_load(p.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or set(data) != set(CLASSES):
        got = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{p}: prompts must map exactly the classes {list(CLASSES)} to lists, got {got}")
    for cls in CLASSES:
        v = data[cls]
        if not isinstance(v, list) or not v or not all(isinstance(s, str) and s.strip() for s in v):
            raise ValueError(f"{p}: key {cls!r} must be a non-empty list of non-empty strings, got {v!r}")
    return {c: [s.strip() for s in data[c]] for c in CLASSES}


def combine(per_prompt: np.ndarray, prompt_class: list[int]) -> np.ndarray:
    """``[N_prompts, h, w]`` soft maps -> ``[3, h, w]`` class maps (max per class, sum <= 1)."""
    out = np.zeros((len(CLASSES),) + per_prompt.shape[1:], np.float32)
    for p, c in enumerate(prompt_class):
        out[c] = np.maximum(out[c], per_prompt[p])
    total = out.sum(0, keepdims=True)
    return np.where(total > 1.0, out / np.maximum(total, 1e-12), out)


def _expand(vision, n: int):
    """The vision encoder output of one image repeated (as views) for ``n`` prompts."""
    import torch

    def rep(x):
        if isinstance(x, tuple):
            return tuple(rep(t) for t in x)
        return x.expand(n, *x.shape[1:]) if isinstance(x, torch.Tensor) else x

    return type(vision)(**{k: rep(v) for k, v in vision.items()})


def load_model(weights: str, device):
    require_transformers("sam3")
    folder = require_path(weights, "sam3", hint=WEIGHTS_HINT)
    check_hf_config(folder, "sam3", ("sam3", "sam3_video"), WEIGHTS_HINT)
    from transformers import AutoTokenizer, Sam3Model

    try:
        tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except (OSError, ValueError) as e:
        raise FileNotFoundError(f"teacher 'sam3': no tokenizer in {folder} ({e}); {WEIGHTS_HINT}") from None
    model = Sam3Model.from_pretrained(str(folder), local_files_only=True).eval().to(device)
    mean, std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
    pre = folder / "preprocessor_config.json"
    if pre.is_file():
        cfg = json.loads(pre.read_text(encoding="utf-8"))
        mean, std = cfg.get("image_mean", mean), cfg.get("image_std", std)
    return model, tokenizer, tuple(mean), tuple(std)


class Sam3Teacher:
    name = "sam3"

    def __init__(self, opts: TeacherOptions):
        self.opts = opts
        self.kinds = ("sat_sem",) if opts.view == "sat" else ("grd_sem",)
        self.prompts = opts.prompts or load_prompts(None)
        self.model, self.tokenizer, self.mean, self.std = load_model(opts.weights, opts.device)
        side = int(self.model.config.vision_config.backbone_config.image_size)
        self.side = int((opts.input_size or [side])[0])
        if opts.input_size and (len(opts.input_size) != 2 or opts.input_size[0] != opts.input_size[1]):
            raise ValueError(f"teacher 'sam3' takes square inputs: --input-size S or S S, "
                             f"got {opts.input_size}")
        self.prompt_list = [(CLASSES.index(c), t) for c in CLASSES for t in self.prompts[c]]
        self.text = self._encode_prompts([t for _, t in self.prompt_list])
        self.sha = weights_sha256(opts.weights)

    def provenance(self):
        from geosem.data.targets import Provenance

        extra = {"view": self.opts.view, "camera": self.opts.camera,
                 "tiles": self.opts.tiles if self.opts.camera == "equirect" else 0}
        return Provenance("sam3", VERSION, [self.side, self.side], self.sha, self.prompts, extra)

    def _encode_prompts(self, texts: list[str]):
        import torch

        max_len = min(32, int(self.model.config.text_config.max_position_embeddings))
        enc = self.tokenizer(texts, padding="max_length", max_length=max_len, truncation=True,
                             return_tensors="pt").to(self.opts.device)
        with torch.no_grad():
            feats = self.model.get_text_features(input_ids=enc["input_ids"],
                                                 attention_mask=enc["attention_mask"])
        return feats, enc["attention_mask"]

    def _prompt_maps(self, x) -> np.ndarray:
        """Pixel values ``[1, 3, S, S]`` -> per-prompt soft maps ``[N, m, m]`` (mask resolution).

        The vision features are computed once and shared (expanded) by a batch of prompts; the
        prompt-conditioned DETR encoder/decoder runs on ``prompt_batch`` prompts at a time.
        """
        import torch
        from transformers.modeling_outputs import BaseModelOutputWithPooling

        feats, mask = self.text
        vision = self.model.get_vision_features(pixel_values=x)
        maps = []
        step = max(1, self.opts.prompt_batch)
        for i in range(0, len(self.prompt_list), step):
            j = min(i + step, len(self.prompt_list))
            t = BaseModelOutputWithPooling(last_hidden_state=feats.last_hidden_state[i:j],
                                           pooler_output=feats.pooler_output[i:j])
            out = self.model(vision_embeds=_expand(vision, j - i), text_embeds=t, attention_mask=mask[i:j])
            score = torch.sigmoid(out.pred_logits.float()) * torch.sigmoid(out.presence_logits.float())
            soft = torch.sigmoid(out.pred_masks.float()) * score[..., None, None]  # [n, Q, m, m]
            maps.append(soft.amax(dim=1))
        return torch.cat(maps).cpu().numpy()

    def segment_square(self, img: np.ndarray) -> np.ndarray:
        """Square RGB ``uint8 [S', S', 3]`` -> class maps ``float32 [3, S', S']``."""
        import cv2
        import torch

        from devices import feature_region

        x = to_input(img, (self.side, self.side), self.mean, self.std, self.opts.device)
        with torch.no_grad(), feature_region(self.opts.device):
            per_prompt = self._prompt_maps(x)
        classes = combine(per_prompt, [c for c, _ in self.prompt_list])
        h, w = img.shape[:2]
        up = np.stack([cv2.resize(c, (w, h), interpolation=cv2.INTER_LINEAR) for c in classes])
        return np.clip(up, 0.0, 1.0)

    def predict(self, image_rgb_uint8: np.ndarray, meta: ImageMeta) -> dict[str, dict[str, np.ndarray]]:
        if self.opts.camera == "satellite":
            probs = self.segment_square(image_rgb_uint8)
            return {"sat_sem": {"probs": probs.astype(np.float16)}}
        h, w = image_rgb_uint8.shape[:2]
        img = resize_rgb(image_rgb_uint8, (self.side, max(1, round(self.side * w / h))))
        wrap = self.opts.camera == "equirect"  # pinhole: square tiles across the width, no wrap
        probs = segment_panorama(img, self.segment_square, self.opts.tiles, wrap)
        return {"grd_sem": {"probs": probs.astype(np.float16)}}


def build(opts: TeacherOptions) -> Sam3Teacher:
    return Sam3Teacher(opts)

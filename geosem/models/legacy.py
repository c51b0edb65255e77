"""Old checkpoint layouts, upgraded at load (``geosem.train.checkpoint.load_model_weights``).

Parameters whose gradient is identically zero were removed from the models (a parameter that
cannot learn should not exist; tests/test_models_zero_grad.py); checkpoints written before still
load, the removed part dropped and named in a log line:

- the fused ``<block>.qkv.bias [3 dim]`` of a planar attention block
  (:class:`geosem.models.planar.PlanarBlock`) -> ``<block>.q_bias`` and ``<block>.v_bias``; its key
  third is dropped (the softmax ignores a bias added to every key's score);
- the bias of a convolution followed by an instance norm (DenseFlow's ``RefineNet``; a module
  with a ``cancelled_bias`` attribute naming why): dropped (the norm subtracts it);
- the weights of a module the model no longer builds because its config leaves it unused (the
  model's ``unused_modules``: top-level name -> why; the FG^2 family's semantic head under
  ``loss.semantic=false``): dropped.
"""

from __future__ import annotations

import logging

from torch import nn


def upgrade_legacy_weights(model: nn.Module, weights: dict, where: str, log=None) -> dict:
    """``weights`` in the layout of ``model`` (see the module docstring); other weights unchanged."""
    from geosem.models.planar import PlanarBlock

    log = log or logging.getLogger("geosem.train")
    modules = dict(model.named_modules())
    out = dict(weights)
    unused = getattr(model, "unused_modules", {}) or {}
    for top, why in unused.items():
        gone = sorted(k for k in out if k.split(".", 1)[0] == top)
        if gone and top not in modules:
            for k in gone:
                out.pop(k)
            log.info(
                "%s: dropped %d tensor(s) of %s (%s), which this model does not build: %s",
                where,
                len(gone),
                top,
                why,
                ", ".join(gone),
            )
    for key in list(out):
        prefix, _, leaf = key.rpartition(".")
        module = modules.get(prefix)
        if isinstance(module, nn.Linear) and leaf == "bias" and module.bias is None:
            block = modules.get(prefix.rpartition(".")[0])
            if isinstance(block, PlanarBlock) and prefix.endswith(".qkv"):
                bp = prefix.rpartition(".")[0]
                q, k, v = out.pop(key).chunk(3)
                out[f"{bp}.q_bias"], out[f"{bp}.v_bias"] = q.clone(), v.clone()
                log.info(
                    "%s: %s is the old fused q/k/v bias: loaded its query and value thirds as "
                    "%s.q_bias / %s.v_bias and dropped its key third (max |b_k| %.3g; a softmax "
                    "ignores a bias added to every key's score, so it never changed an output)",
                    where,
                    key,
                    bp,
                    bp,
                    float(k.abs().max()) if k.numel() else 0.0,
                )
        elif leaf == "bias" and getattr(module, "cancelled_bias", None) and module.bias is None:
            b = out.pop(key)
            log.info(
                "%s: dropped %s (max |b| %.3g): %s, so it never changed an output",
                where,
                key,
                float(b.abs().max()) if b.numel() else 0.0,
                module.cancelled_bias,
            )
    return out

"""Global batch on any number of processes: the same run on 1, 2, 3 and 5 gloo CPU processes,
whose shards are uneven, ends with the one-process weights (<= 1e-5 on every tensor).

- the toy doubles at the paper's global batch 24 (2: 12 + 12, 3: 8 x 3, 5: 5, 5, 5, 5, 4);
- the real tiny GS-FG^2 with FG^2's BatchNorm projector (``GlobalBatchNorm2d``) at global batch 7
  (the tiny set has 10 training samples; 2: 4 + 3, 3: 3, 2, 2, 5: 2, 2, 1, 1, 1), so every term's
  pooled denominator, the BatchNorm statistics and the per-sample draws see shards of two sizes.

Tolerance: 1e-5 (reduction order only), except the attention key bias (see
tests/test_train_scale_invariance.py: its gradient is zero in exact arithmetic and Adam turns
rounding noise into steps of up to ``lr``); issue 24 removes that bias, after which this
exception goes.
"""

import pytest
import torch
from dist_helpers import final_weights, train

STEPS = 4
WORLDS = (1, 2, 3, 5)
COMMON = [f"train.max_steps={STEPS}", "train.val_every=-1", "train.image_every=0", "train.ckpt_every=0",
          "train.log_every=1", "run.deterministic=true", "train.mixed_precision='no'"]
TOY = ["data.dataset=toy", "model.backend=toy", "train.global_batch=24", "train.lr=0.01", "run.device=cpu",
       "train.val_images=0"]
TINY = ["train.global_batch=7", "train.lr=1e-4", "model.projector=fg2", "model.proj_dims=[16]",
        "model.proj_attn_layers=1", "model.proj_attn_heads=2", "model.proj_norm=global_batch",
        "data.root=data_cache/synth_tiny/VIGOR"]  # under the test's working directory (tests/conftest.py)
TOL, KEY_BIAS_TOL = 1e-5, 2 * 1e-4 * STEPS * 1.01  # issue 24: the key bias goes, and so does its tolerance


def _max_diffs(one: dict[str, torch.Tensor], other: dict[str, torch.Tensor]) -> dict[str, float]:
    assert sorted(one) == sorted(other)
    out = {}
    for k, a in one.items():
        d = (a.double() - other[k].double()).abs()
        if k.endswith("qkv.bias"):  # the key third [D:2D] of a fused qkv bias (issue 24)
            n = a.numel() // 3
            out[k + "[key]"] = float(d[n:2 * n].max())
            d[n:2 * n] = 0
        out[k] = float(d.max()) if d.numel() else 0.0
    return out


def _check(one, other, world):
    diffs = _max_diffs(one, other)
    worst = max((d, k) for k, d in diffs.items() if not k.endswith("[key]"))
    keys = [d for k, d in diffs.items() if k.endswith("[key]")]
    print(f"{world} processes: max {worst[0]:.2e} ({worst[1]}), key bias {max(keys, default=0):.2e}")
    bad = {k: d for k, d in diffs.items() if d > (KEY_BIAS_TOL if k.endswith("[key]") else TOL)}
    assert not bad, f"{world} processes differ from 1: {bad}"


@pytest.mark.slow
def test_toy_global_batch_24_on_1_2_3_5_processes(tmp_path):
    runs = {w: final_weights(train(tmp_path / f"w{w}", "tiny", *COMMON, *TOY, processes=w, timeout=600),
                             STEPS) for w in WORLDS}
    for w in WORLDS[1:]:
        _check(runs[1], runs[w], w)
    log = (tmp_path / "w5" / "train.log").read_text()
    assert "global batch 24 = 5 per device on 4 and 4 on 1 of the 5 process(es)" in log


@pytest.mark.slow
def test_tiny_fg2_uneven_shards_on_1_2_3_5_processes(tmp_path):
    runs = {w: final_weights(train(tmp_path / f"w{w}", "tiny", *COMMON, *TINY, processes=w, timeout=600),
                             STEPS) for w in WORLDS}
    assert any(k.endswith("running_var") for k in runs[1])  # the BatchNorm statistics are compared
    for w in WORLDS[1:]:
        _check(runs[1], runs[w], w)

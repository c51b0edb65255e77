"""The frozen-encoder feature cache (geosem/models/featcache.py) against the uncached path."""

from __future__ import annotations

import torch
from omegaconf import OmegaConf

from geosem.models.config import EncoderConfig
from geosem.models.encoders import build_encoder
from geosem.models.featcache import FeatureCache


def _encoder(seed: int = 0, channels: int = 16):
    cfg = OmegaConf.structured(EncoderConfig(name="cnn_circ", channels=channels, init_seed=seed))
    return build_encoder(cfg)


def test_cnn_circ_is_equivariant_to_whole_stride_rolls():
    enc = _encoder()
    x = torch.rand(2, 3, 32, 64)
    f = enc(x, True, wrap=True)["appearance"]
    for q in (1, 3, 7):
        g = enc(torch.roll(x, -8 * q, -1), True, wrap=True)["appearance"]
        torch.testing.assert_close(g, torch.roll(f, -q, -1), rtol=0, atol=1e-5)
    # zero padding (tiles) is not circular: the same roll changes the features at the seam
    g0 = enc(torch.roll(x, -8, -1), True, wrap=False)["appearance"]
    assert not torch.allclose(g0, torch.roll(enc(x, True, wrap=False)["appearance"], -1, -1), atol=1e-4)


def test_cached_features_match_the_uncached_path_for_every_roll(tmp_path):
    enc = _encoder()
    cache = FeatureCache(enc, tmp_path)
    base = torch.rand(3, 3, 32, 64)
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):  # every epoch a new roll of the same images: first misses, then hits
        k = torch.randint(0, 64, (3,), generator=gen)
        rolled = torch.stack([torch.roll(base[i], -int(k[i]), -1) for i in range(3)])
        want = enc(rolled, True, wrap=True)
        got = cache.features(rolled, True, wrap=True, rolls=k)
        torch.testing.assert_close(got["appearance"], want["appearance"], rtol=0, atol=1e-5)
        assert len(got["radial_feats"]) == len(want["radial_feats"]) == 1
    assert cache.misses == 3 and cache.hits == 6
    sat = torch.rand(2, 3, 32, 32)
    torch.testing.assert_close(cache.features(sat, False)["appearance"], enc(sat, False)["appearance"],
                               rtol=0, atol=1e-5)


def test_cache_persists_and_is_rebuilt_when_its_inputs_change(tmp_path):
    enc = _encoder()
    x = torch.rand(1, 3, 32, 64)
    FeatureCache(enc, tmp_path).features(torch.roll(x, -5, -1), True, wrap=True, rolls=torch.tensor([5]))
    again = FeatureCache(enc, tmp_path)  # a new process: read from disk
    again.features(torch.roll(x, -13, -1), True, wrap=True, rolls=torch.tensor([13]))
    assert (again.hits, again.misses) == (1, 0)
    changed = x.clone()
    changed[0, 0, 0, 0] += 0.5  # another image content: a miss, never the stale entry
    again.features(changed, True, wrap=True, rolls=torch.tensor([0]))
    assert again.misses == 1
    other = FeatureCache(_encoder(seed=1), tmp_path)  # other weights: another folder
    assert other.dir != again.dir
    out = other.features(torch.roll(x, -5, -1), True, wrap=True, rolls=torch.tensor([5]))
    assert other.misses == 1
    want = _encoder(seed=1)(torch.roll(x, -5, -1), True, wrap=True)["appearance"]
    torch.testing.assert_close(out["appearance"], want, rtol=0, atol=1e-5)


def test_cache_refuses_a_trainable_or_non_equivariant_encoder(tmp_path):
    import pytest

    cfg = OmegaConf.structured(EncoderConfig(name="cnn_circ", channels=16, trainable=True))
    with pytest.raises(ValueError, match="frozen encoder"):
        FeatureCache(build_encoder(cfg), tmp_path)
    small = build_encoder(OmegaConf.structured(EncoderConfig(name="cnn_small", channels=16)))
    with pytest.raises(ValueError, match="roll-equivariant"):
        FeatureCache(small, tmp_path).features(torch.rand(1, 3, 32, 64), True, wrap=True,
                                               rolls=torch.tensor([3]))


def test_oracle_encoder_reads_the_semantic_targets_and_trains_the_rest():
    from geosem.models.testing import random_batch, tiny_config
    from geosem.train.build import build_model

    cfg = tiny_config("cnn_small", "radial",
                      **{"model.encoder.name": "oracle_sem", "model.encoder.channels": 4})
    model = build_model(cfg).train()
    batch = random_batch(2, (32, 64), (32, 32), "equirect")
    batch["tgt_grd_sem"] = torch.zeros(2, 3, 32, 64)
    batch["tgt_grd_sem"][:, 0, 16:] = 1.0  # paved below the horizon, sky above
    batch["tgt_sat_sem"] = torch.zeros(2, 3, 32, 32)
    batch["tgt_sat_sem"][:, 1] = 1.0
    feats = model.encoder.from_targets(batch["tgt_grd_sem"], True)["appearance"]
    assert feats.shape == (2, 4, 4, 8)
    assert torch.equal(feats[:, 0, 2:], torch.ones(2, 2, 8))
    assert torch.equal(feats[:, 3, :2], torch.ones(2, 2, 8))
    pred = model(batch)
    sum(v.float().sum() for v in pred.values() if torch.is_tensor(v) and v.requires_grad).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    import pytest

    with pytest.raises(ValueError, match="semantic targets"):
        model.encoder(batch["grd"])


def test_an_old_config_with_imagenet_norm_still_loads(tmp_path):
    from geosem.config import load_config

    old = tmp_path / "old.yaml"
    old.write_text("base: " + str(__import__("geosem.config", fromlist=["x"]).resolve_config_path("tiny"))
                   + "\nmodel:\n  encoder: {imagenet_norm: false}\n")
    assert load_config(old).model.encoder.input_norm == "fg2_unit"
    old.write_text(old.read_text().replace("false", "true"))
    assert load_config(old).model.encoder.input_norm == "imagenet"

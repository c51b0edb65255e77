"""The host data path: uint8 images in the batch, float32 in [0, 1] on the device; pinned
batches for an accelerator; persistent training workers that load the right epoch."""

import numpy as np
import pytest
import torch

from geosem.data.images import float_images, unit_float
from geosem.train import build
from geosem.train.evaluate import to_device


def test_unit_float_and_to_device():
    img = torch.randint(0, 256, (2, 3, 4, 5), dtype=torch.uint8)
    f = unit_float(img)
    assert f.dtype == torch.float32 and torch.equal(f, img.float() / 255)
    assert unit_float(f) is f
    batch = {"grd": img, "sat": img[:, :, :4, :4], "K": torch.zeros(2, 3, 3), "sample_id": ["a", "b"]}
    moved = to_device(batch, torch.device("cpu"))
    assert moved["grd"].dtype == torch.float32 and torch.equal(moved["grd"], f)
    assert moved["sat"].dtype == torch.float32 and moved["sample_id"] == ["a", "b"]
    assert batch["grd"].dtype == torch.uint8  # the host batch is not changed
    assert float_images(moved) is moved


@pytest.mark.parametrize("encoder", ["cnn_small", "dinov2"])
def test_encoders_take_uint8_as_its_float(encoder):
    """An encoder given the loader's uint8 converts on its device: the same features as [0, 1]."""
    from geosem.models.encoders import build_encoder
    from geosem.models.testing import TINY_SIZES, tiny_config

    cfg = tiny_config(encoder)
    torch.manual_seed(0)
    enc = build_encoder(cfg.model.encoder).eval()
    hw = TINY_SIZES[encoder][0]
    img = torch.randint(0, 256, (1, 3, *hw), dtype=torch.uint8)
    with torch.no_grad():
        a, b = enc(img), enc(img.float() / 255)
    assert torch.equal(a["appearance"], b["appearance"])


def test_denseflow_resnet_takes_uint8():
    from geosem.models.denseflow import ResNetFeatures

    torch.manual_seed(0)
    net = ResNetFeatures([8, 8, 16, 16], 1, torch.nn.BatchNorm2d).eval()
    img = torch.randint(0, 256, (1, 3, 32, 32), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(net(img), net(img.float() / 255))


def test_pin_memory_only_for_accelerators():
    assert not build.pin_memory_for("cpu")
    assert build.pin_memory_for("cuda:0") and build.pin_memory_for("npu:3")


class _EpochEcho(torch.utils.data.Dataset):
    """Returns the epoch the worker's copy was set to (the stale-copy hazard of persistent workers)."""

    def __init__(self):
        self.epoch = 0

    def set_epoch(self, e):
        self.epoch = e

    def __len__(self):
        return 8

    def __getitem__(self, i):
        return {"epoch": torch.tensor(self.epoch), "draw": torch.rand(())}


def test_persistent_workers_load_the_epoch_of_the_main_process():
    from _train_toy import toy_config

    from geosem.train.batching import resolve_batch

    cfg = toy_config("data.num_workers=1")
    ds = build.EpochSeeded(_EpochEcho(), seed=3)
    loader = build.train_loader(cfg, ds, resolve_batch(4, 0, 1), 0)
    assert loader.persistent_workers and not loader.pin_memory
    seen = {}
    for epoch in range(3):
        ds.set_epoch(epoch)
        loader.sampler.set_epoch(epoch, 0)
        build.seed_train_loader(loader, 0, 0, epoch)
        batches = list(loader)
        seen[epoch] = batches
        assert all(int(e) == epoch for b in batches for e in b["epoch"])
    # the per-sample draws depend on (seed, epoch, index) only: as without workers
    ref = build.EpochSeeded(_EpochEcho(), seed=3)
    for epoch, batches in seen.items():
        idx = [int(i) for b in batches for i in b["_index"]]
        want = [float(ref[(epoch, i)]["draw"]) for i in idx]
        got = [float(d) for b in batches for d in b["draw"]]
        assert np.allclose(got, want, rtol=0, atol=0)

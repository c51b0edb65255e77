"""Decoding: header sizes, reduced JPEG decoding, resizing of target maps, collation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from data_fixtures import write_image

from geosem.data.io import header_size, image_size, read_bytes, read_rgb, reduce_flag, resize_map
from geosem.data.sample import collate


@pytest.mark.parametrize("native,out,factor", [((1024, 2048), (320, 640), 2), ((1024, 2048), (128, 256), 8),
                                               ((1024, 2048), (256, 512), 4), ((1024, 2048), (1024, 2048), 1),
                                               ((375, 1242), (256, 1024), 1)])
def test_reduce_factor(native, out, factor):
    assert reduce_flag("jpeg", native, out)[1] == factor
    assert reduce_flag("png", native, out)[1] == 1


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_header_size_and_reduced_decode(tmp_path, ext):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (200, 400, 3)).astype(np.uint8), (0, 0), 3)
    p = tmp_path / f"x{ext}"
    write_image(p, img)
    assert header_size(read_bytes(p), p)[1:] == (200, 400) and image_size(p) == (200, 400)
    small, native = read_rgb(p, (50, 100))
    assert native == (200, 400) and small.shape == (50, 100, 3) and small.dtype == np.uint8
    ref = cv2.resize(read_rgb(p)[0], (100, 50), interpolation=cv2.INTER_AREA)
    assert np.abs(small.astype(float) - ref).mean() < 3.0  # DCT-domain reduction ~ area average
    full, _ = read_rgb(p)
    assert np.abs(full.astype(float) - img).mean() < 3.0  # RGB order preserved


def test_resize_map_kinds():
    depth = np.zeros((8, 16), np.float32)
    depth[:, 8:] = 10.0
    near = resize_map(depth, (4, 8), "nearest")
    assert set(np.unique(near)) <= {0.0, 10.0} and near.shape == (4, 8)
    probs = np.random.default_rng(0).random((3, 8, 16)).astype(np.float32)
    area = resize_map(probs, (4, 8), "area")
    assert area.shape == (3, 4, 8)
    np.testing.assert_allclose(area[:, 0, 0], probs[:, :2, :2].mean(axis=(1, 2)), rtol=1e-5)


def test_collate_stacks_tensors_and_lists_strings():
    s = [{"grd": torch.zeros(3, 2, 4), "sample_id": f"a/{i}", "gt_yaw_deg": torch.tensor(float(i))}
         for i in range(3)]
    b = collate(s)
    assert b["grd"].shape == (3, 3, 2, 4) and b["sample_id"] == ["a/0", "a/1", "a/2"]
    assert torch.equal(b["gt_yaw_deg"], torch.tensor([0.0, 1.0, 2.0]))

"""Decoding: header sizes, reduced JPEG decoding, resizing of target maps, collation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from data_fixtures import write_image

from geosem.data import io
from geosem.data.io import area_resize, header_size, image_size, read_bytes, read_rgb, reduce_flag, resize_map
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


def _cv_area(img, hw):
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("shape,out,fast", [
    ((80, 160, 3), (50, 100), True),  # 8 / 5 both axes: VIGOR's 1024x512 -> 320x640 after the 1/2 decode
    ((40, 40, 3), (32, 32), True),  # 5 / 4: the 640-px tile -> 512
    ((30, 45, 3), (20, 30), True),  # 3 / 2
    ((40, 64, 3), (40, 40), True),  # one axis only
    ((64, 48), (40, 30), True),  # single channel
    ((64, 128, 3), (32, 64), False),  # integer factor: OpenCV's own fast path
    ((71, 100, 3), (50, 70), False),  # period 71 > AREA_MAX_PERIOD
    ((20, 40, 3), (30, 60), False),  # upscale
])
def test_area_resize_matches_opencv_inter_area(shape, out, fast, monkeypatch):
    img = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    ref = _cv_area(img, out)
    if fast:  # the matrix path must not call cv2.resize
        monkeypatch.setattr(io.cv2, "resize", lambda *a, **k: pytest.fail("cv2.resize called"))
    got = area_resize(img, out)
    monkeypatch.undo()
    assert got.shape == ref.shape and got.dtype == np.uint8
    diff = np.abs(got.astype(int) - ref)
    assert diff.max() <= 1 and diff.mean() < 0.01  # float summation order only


def _area_resize_previous(img, out_hw):
    """The fast path of ``area_resize`` as first written (issue 23): vertical pass ``[q, p] @
    [p, W C]`` per block (numpy), horizontal pass ``[rows, p C] @ kron(W^T, I_C)`` (torch),
    ``np.rint`` + clip. The reference the current one must reproduce pixel for pixel."""
    (h, w), (oh, ow) = img.shape[:2], out_hw
    c = img.shape[2] if img.ndim == 3 else 1
    x = img.astype(np.float32)
    if oh != h:
        wy = io._area_period(h, oh)
        q, p = wy.shape
        x = np.matmul(wy, x.reshape(h // p, p, w * c))
    if ow != w:
        wx = io._area_period(w, ow)
        q, p = wx.shape
        kron = torch.from_numpy(np.kron(wx.T, np.eye(c, dtype=np.float32)))
        x = (torch.from_numpy(x.reshape(-1, p * c)) @ kron).numpy()
    out = np.rint(x.reshape((oh, ow, c) if img.ndim == 3 else (oh, ow)))
    return np.clip(out, 0, 255, out=out).astype(np.uint8)


def _area_exact(img, out_hw):
    """The exactly rounded area average in integers: one period's weights are ``k / p`` with
    integer ``k`` (overlaps in units of ``1 / q`` input pixel), so every output is an integer
    over ``p_y p_x``, rounded here half to even as OpenCV's ``saturate_cast``."""
    def ints(n_in, n_out):  # integer weights of one period [q, p], and p
        g = np.gcd(n_in, n_out)
        p, q = n_in // g, n_out // g
        k = np.zeros((q, p), np.int64)
        for j in range(q):
            a, b = j * p, (j + 1) * p
            for i in range(a // q, -(-b // q)):
                k[j, i] = min(b, (i + 1) * q) - max(a, i * q)
        return k, p
    (h, w), (oh, ow) = img.shape[:2], out_hw
    (ky, py), (kx, px) = ints(h, oh), ints(w, ow)
    x = img.astype(np.int64).reshape(h // py, py, w // px, px, -1)
    num = np.einsum("ji,biaxc,kx->bjakc", ky, x, kx, optimize=True).reshape(oh, ow, -1)
    fl, rem = np.divmod(num, py * px)
    out = fl + ((2 * rem > py * px) | ((2 * rem == py * px) & (fl % 2 == 1)))
    return np.clip(out, 0, 255).astype(np.uint8).reshape((oh, ow, *img.shape[2:]))


def _test_images(shape):
    rng = np.random.default_rng(sum(shape))
    noise = rng.integers(0, 256, shape, dtype=np.uint8)
    smooth = cv2.GaussianBlur(noise, (0, 0), 3)
    steps = (noise // 64 * 64 + rng.integers(0, 2, shape) * 32).astype(np.uint8)  # many exact ties
    return {"noise": noise, "smooth": smooth, "steps": steps, "flat": np.full(shape, 255, np.uint8)}


@pytest.mark.parametrize("shape,out", [
    ((512, 1024, 3), (320, 640)),  # VIGOR panorama after the 1/2 decode: 8 / 5 on both axes
    ((640, 640, 3), (512, 512)),  # VIGOR tile: 5 / 4
    ((80, 160, 3), (50, 100)), ((40, 40), (32, 32)),  # the same factors, small, single channel
    ((80, 64, 3), (50, 64)), ((40, 80, 3), (40, 64)),  # one axis only
    ((100, 80, 3), (100, 64)), ((130, 40), (104, 40)),  # one axis, several strips of rows
    ((30, 70, 3), (20, 40)),  # 3 / 2 by 7 / 4: p_y p_x odd, no exact ties
    ((45, 21, 4), (27, 15)),  # 5 / 3 by 7 / 5, 4 channels
])
def test_area_resize_is_exact_and_equals_the_previous_implementation(shape, out):
    """At VIGOR's factors (and wherever p_y p_x is odd, or every weight is dyadic) the float32
    products round to the exactly rounded area average, so the output is the same as the
    previous implementation's (and within 1 level of OpenCV's), pixel for pixel, ties
    included."""
    for name, img in _test_images(shape).items():
        got = area_resize(img, out)
        assert got.shape == (*out, *shape[2:]) and got.dtype == np.uint8, name
        np.testing.assert_array_equal(got, _area_resize_previous(img, out), err_msg=name)
        np.testing.assert_array_equal(got, _area_exact(img, out), err_msg=name)
        ref = _cv_area(img, out).reshape(got.shape)
        assert np.abs(got.astype(int) - ref).max() <= 1, name


def test_area_resize_rounds_half_to_even_and_saturates():
    """The final ``convertScaleAbs`` is ``np.rint`` (half to even) + clip on every multiple of
    1/64 in [0, 255] (the 8 / 5 grid, ties included) and its float neighbours."""
    v = (np.arange(255 * 64 + 1, dtype=np.float32) / 64)[None]
    v = np.concatenate([v, np.nextafter(v, np.float32(300)), np.nextafter(v, np.float32(-1))])
    v = np.clip(v, 0, np.float32(255.49))
    np.testing.assert_array_equal(cv2.convertScaleAbs(v), np.clip(np.rint(v), 0, 255).astype(np.uint8))


def test_area_pass_split_over_columns_is_the_same(monkeypatch):
    """Bit for bit on what area_resize passes (uint8 levels as float32: every product and partial
    sum exact, so no summation order matters); within float rounding on arbitrary floats, where
    the BLAS kernel for a narrow column block may sum in another order (seen on AMD EPYC)."""
    rng = np.random.default_rng(4)
    levels = rng.integers(0, 256, (64 * 3, 50)).astype(np.float32)
    floats = rng.random((64 * 3, 50)).astype(np.float32)
    wts = io._area_period(64, 40)
    whole = [io._area_pass(x, wts, 3) for x in (levels, floats)]
    monkeypatch.setattr(io, "_AREA_MAX_GEMM", 7 * wts.size)  # 7 columns per product
    np.testing.assert_array_equal(io._area_pass(levels, wts, 3), whole[0])
    np.testing.assert_allclose(io._area_pass(floats, wts, 3), whole[1], rtol=1e-6, atol=1e-7)
    assert whole[0].shape == (40 * 3, 50)


def test_area_resize_field_of_view():
    """Output pixel j spans input [j s, (j + 1) s), s = 8 / 5: a block on period boundaries lands
    exactly on its output pixels, and a one-pixel line at any column c gives every output pixel
    its overlap share, 250 |[c, c + 1) & [j s, (j + 1) s)| / s (a shift by a pixel fails)."""
    img = np.zeros((80, 160), np.uint8)
    img[16:32, 48:64] = 200  # input rows 16..32, cols 48..64 -> output 10..20, 30..40
    got = area_resize(img, (50, 100))
    want = np.zeros((50, 100), np.uint8)
    want[10:20, 30:40] = 200
    np.testing.assert_array_equal(got, want)
    s, j = 1.6, np.arange(100)
    for c in (0, 1, 37, 101, 158, 159):
        line = np.zeros((80, 160), np.uint8)
        line[:, c] = 250
        prof = area_resize(line, (50, 100))[25].astype(float)
        overlap = np.clip(np.minimum(c + 1, (j + 1) * s) - np.maximum(c, j * s), 0, None)
        np.testing.assert_allclose(prof, np.rint(250 * overlap / s), atol=1, err_msg=f"column {c}")


def test_reduced_jpeg_decode_keeps_geometry_and_matches_full_decode(tmp_path):
    """read_rgb at VIGOR's ratios (2048 x 1024 -> 640 x 320, here / 8): 1/2 DCT-domain decode + area
    resize against full decode + area resize, and markers at known pixels where they belong."""
    h, w, out = 256, 512, (80, 160)
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 255 // w), (yy * 255 // h), np.full((h, w), 90)], -1).astype(np.uint8)
    marks = [(40, 80), (128, 256), (200, 448), (16, 496)]  # (row, col) of 8 x 8 markers' top-left
    for r, c in marks:
        img[r : r + 8, c : c + 8] = 255
    p = tmp_path / "pano.jpg"
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    buf.tofile(str(p))
    assert reduce_flag("jpeg", (h, w), out)[1] == 2
    got, native = read_rgb(p, out)
    assert native == (h, w) and got.shape == (*out, 3)
    ref = _cv_area(read_rgb(p)[0], out)  # full decode, then the same area resize
    diff = np.abs(got.astype(int) - ref)
    assert diff.mean() < 1.0 and diff.max() <= 40  # measured on this image: mean 0.15, max 17
    s = w / out[1]  # 3.2 input px per output px on both axes
    for r, c in marks:  # marker centre (r + 4, c + 4) in input px -> (r + 4) / s - 0.5 in output px
        win = got[..., 2].astype(float) - 90  # the blue channel is flat 90 except at the markers
        r0, c0 = int((r + 4) / s), int((c + 4) / s)
        patch = np.clip(win[r0 - 3 : r0 + 4, c0 - 3 : c0 + 4], 0, None)
        ys, xs = np.mgrid[r0 - 3 : r0 + 4, c0 - 3 : c0 + 4]
        cy, cx = (patch * ys).sum() / patch.sum(), (patch * xs).sum() / patch.sum()
        assert abs(cy - ((r + 4) / s - 0.5)) < 0.5 and abs(cx - ((c + 4) / s - 0.5)) < 0.5, (r, c, cy, cx)


def test_rgb_decode_flag_and_the_bgr_fallback_agree(tmp_path, monkeypatch):
    noise = np.random.default_rng(2).integers(0, 255, (96, 160, 3)).astype(np.uint8)
    img = cv2.GaussianBlur(noise, (0, 0), 2)
    for ext in (".jpg", ".png"):
        p = tmp_path / f"x{ext}"
        write_image(p, img)
        a, _ = read_rgb(p, (60, 100))
        monkeypatch.setattr(io, "_COLOR_RGB", None)  # an OpenCV before 4.11: BGR decode + cvtColor
        assert io.rgb_flag(cv2.IMREAD_COLOR) is None
        b, _ = read_rgb(p, (60, 100))
        monkeypatch.undo()
        np.testing.assert_array_equal(a, b)
        assert np.abs(a.astype(float) - _cv_area(img, (60, 100))).mean() < 3.0  # RGB, not BGR


def test_resize_map_kinds():
    depth = np.zeros((8, 16), np.float32)
    depth[:, 8:] = 10.0
    near = resize_map(depth, (4, 8), "nearest")
    assert set(np.unique(near)) <= {0.0, 10.0} and near.shape == (4, 8)
    probs = np.random.default_rng(0).random((3, 8, 16)).astype(np.float32)
    area = resize_map(probs, (4, 8), "area")
    assert area.shape == (3, 4, 8)
    np.testing.assert_allclose(area[:, 0, 0], probs[:, :2, :2].mean(axis=(1, 2)), rtol=1e-5)


class _SemItems(torch.utils.data.Dataset):
    def __len__(self):
        return 4

    def __getitem__(self, i):
        sem = torch.arange(24, dtype=torch.float32).reshape(2, 3, 4) / (i + 1)
        return {"tgt_grd_sem": sem.half() if i % 2 == 0 else sem, "tgt_sat_sem": sem.half(),
                "grd": torch.full((3, 2, 4), i, dtype=torch.uint8)}


@pytest.mark.parametrize("workers", [0, 1])
def test_collate_writes_float16_soft_classes_into_the_float32_batch(workers):
    """Items may hold their soft-class maps in float16 (as stored); the batch is float32 (the
    contract), the values those of the items, in the main process and in a worker (shared memory)."""
    ds = _SemItems()
    loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=workers, collate_fn=collate)
    (b,) = list(loader)
    for key in ("tgt_grd_sem", "tgt_sat_sem"):
        assert b[key].dtype == torch.float32 and b[key].shape == (4, 2, 3, 4)
        assert torch.equal(b[key], torch.stack([ds[i][key].float() for i in range(4)]))
    assert b["grd"].dtype == torch.uint8
    with pytest.raises(RuntimeError, match="cannot be stacked"):
        collate([{"tgt_grd_sem": torch.zeros(1, 2).half()}, {"tgt_grd_sem": torch.zeros(1, 3)}])


def test_collate_stacks_tensors_and_lists_strings():
    s = [{"grd": torch.zeros(3, 2, 4), "sample_id": f"a/{i}", "gt_yaw_deg": torch.tensor(float(i))}
         for i in range(3)]
    b = collate(s)
    assert b["grd"].shape == (3, 3, 2, 4) and b["sample_id"] == ["a/0", "a/1", "a/2"]
    assert torch.equal(b["gt_yaw_deg"], torch.tensor([0.0, 1.0, 2.0]))


def test_tune_malloc_applies_once_and_can_be_turned_off(monkeypatch):
    """glibc: the loader's malloc settings are in force (mallopt accepted both) and a second call
    does nothing; GEOSEM_MALLOC_TUNING=0 leaves the C library alone; a worker applies them."""
    import ctypes

    monkeypatch.setattr(io, "_malloc_tuned", None)
    monkeypatch.setenv("GEOSEM_MALLOC_TUNING", "0")
    assert io.tune_malloc() is False and io._malloc_tuned is False
    monkeypatch.setattr(io, "_malloc_tuned", None)
    monkeypatch.delenv("GEOSEM_MALLOC_TUNING")
    glibc = hasattr(ctypes.CDLL(None), "gnu_get_libc_version")
    assert io.tune_malloc() is glibc and io.tune_malloc() is glibc
    calls = []
    monkeypatch.setattr(io, "tune_malloc", lambda: calls.append(1))
    io.worker_init(0)
    assert calls == [1]

"""Analytic cases for every convention of geosem.geometry (see docs/conventions.md)."""

import math

import numpy as np
import pytest
import torch
from data_fixtures import shared_data_dir

from geosem.geometry import (
    SE2,
    BEVGrid,
    EquirectCamera,
    PinholeCamera,
    SatelliteCanvas,
    latlon_to_world_px,
    mercator_mpp,
    roll_yaw_deg,
    vigor_offset_to_rowcol,
)
from geosem.geometry.cameras import wrap_u
from geosem.geometry.canvas import rowcol_to_vigor_offset, world_px_to_latlon
from geosem.geometry.se2 import angle_error_deg, wrap_deg_tensor

SHARED = shared_data_dir()


def t(*x):
    return torch.tensor(x, dtype=torch.float32)


# --- yaw and SE(2) -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "yaw, forward_in_sat, right_in_sat",
    [(0.0, (0, 1), (1, 0)), (90.0, (1, 0), (0, -1)), (180.0, (0, -1), (-1, 0)), (-90.0, (-1, 0), (0, 1))],
)
def test_yaw_is_compass_heading_of_forward_axis(yaw, forward_in_sat, right_in_sat):
    T = SE2.from_yaw_t(t(yaw), t(0.0, 0.0))
    assert torch.allclose(T.apply(t(0.0, 1.0)[None]), t(*forward_in_sat)[None], atol=1e-6)
    assert torch.allclose(T.apply(t(1.0, 0.0)[None]), t(*right_in_sat)[None], atol=1e-6)


def test_translation_is_camera_position_in_sat_frame():
    T = SE2.from_yaw_t(t(37.0), t(3.0, -4.0))
    assert torch.allclose(T.apply(torch.zeros(1, 2)), t(3.0, -4.0)[None])


def test_se2_yaw_roundtrip_and_wrap():
    yaws = t(-179.5, -90.0, 0.0, 45.0, 179.0)
    T = SE2.from_yaw_t(yaws, torch.zeros(5, 2))
    assert torch.allclose(T.yaw_deg, yaws, atol=1e-4)
    assert torch.allclose(SE2.from_yaw_t(t(190.0), t(0, 0)).yaw_deg, t(-170.0), atol=1e-4)


def test_se2_compose_inverse_apply():
    g = torch.Generator().manual_seed(0)
    A = SE2.from_yaw_t(torch.rand(4, generator=g) * 360 - 180, torch.randn(4, 2, generator=g))
    B = SE2.from_yaw_t(torch.rand(4, generator=g) * 360 - 180, torch.randn(4, 2, generator=g))
    p = torch.randn(4, 7, 2, generator=g)
    assert torch.allclose((A @ B).apply(p), A.apply(B.apply(p)), atol=1e-5)
    assert torch.allclose(A.inverse().apply(A.apply(p)), p, atol=1e-5)
    ident = A @ A.inverse()
    assert torch.allclose(ident.R, torch.eye(2).expand(4, 2, 2), atol=1e-6)
    assert torch.allclose(ident.t, torch.zeros(4, 2), atol=1e-6)
    # yaws add under composition
    assert torch.allclose(
        angle_error_deg((A @ B).yaw_deg, wrap_deg_tensor(A.yaw_deg + B.yaw_deg)), torch.zeros(4), atol=1e-3
    )


def test_angle_error_wraps():
    assert torch.allclose(angle_error_deg(t(359.0), t(1.0)), t(2.0))
    assert torch.allclose(angle_error_deg(t(-179.0), t(179.0)), t(2.0))
    assert torch.allclose(angle_error_deg(t(10.0), t(190.0)), t(180.0))


# --- satellite canvas ----------------------------------------------------------------------


def test_canvas_centre_and_axes():
    c = SatelliteCanvas(640, 640, 0.1)
    assert torch.allclose(c.to_metres(t(320.0, 320.0)), t(0.0, 0.0))
    # a point one pixel south-east of the centre
    assert torch.allclose(c.to_metres(t(321.0, 321.0)), t(0.1, -0.1))
    xy = torch.randn(10, 2) * 20
    assert torch.allclose(c.to_metres(c.to_pixels(xy)), xy, atol=1e-4)
    rc = torch.rand(10, 2) * 640
    assert torch.allclose(c.to_pixels(c.to_metres(rc)), rc, atol=1e-3)


def test_canvas_resize_keeps_ground_positions():
    c = SatelliteCanvas(640, 640, 0.113248)
    r = c.resized(512)
    assert math.isclose(r.mpp, 0.113248 * 640 / 512)
    assert r.extent_m == pytest.approx(c.extent_m)
    xy = t(5.0, -7.0)
    assert torch.allclose(r.to_pixels(xy) * 640 / 512, c.to_pixels(xy), atol=1e-4)
    with pytest.raises(ValueError, match="aspect"):
        c.resized(512, 256)


def test_canvas_pixel_offset_error_is_k_times_mpp():
    c = SatelliteCanvas(512, 512, 0.2)
    a, b = c.to_metres(t(100.0, 200.0)), c.to_metres(t(100.0, 203.0))
    assert torch.allclose((b - a).norm(), t(0.6))


def test_canvas_normalised_matches_grid_sample():
    c = SatelliteCanvas(8, 8, 1.0)
    img = torch.arange(64, dtype=torch.float32).reshape(1, 1, 8, 8)
    # centre of pixel (row 2, col 5)
    xy = c.to_metres(t(2.5, 5.5))
    grid = c.to_normalised(xy).reshape(1, 1, 1, 2)
    v = torch.nn.functional.grid_sample(img, grid, align_corners=False)
    assert v.item() == pytest.approx(2 * 8 + 5)


def test_canvas_feature_cells_cover_tile():
    c = SatelliteCanvas(640, 640, 0.1)
    cells = c.cell_centres_m(41)
    assert cells.shape == (41, 41, 2)
    assert torch.allclose(cells[20, 20], t(0.0, 0.0), atol=1e-5)
    assert cells[0, 0, 0] < 0 and cells[0, 0, 1] > 0  # row 0 north, col 0 west
    rc = c.metres_to_cell(cells, 41)
    idx = torch.stack(torch.meshgrid(torch.arange(41.0), torch.arange(41.0), indexing="ij"), -1)
    assert torch.allclose(rc, idx, atol=1e-4)


# --- VIGOR labels and Web-Mercator ---------------------------------------------------------


def test_vigor_offset_convention():
    row, col = vigor_offset_to_rowcol(-139.0, -34.0)
    assert (row, col) == (181.0, 354.0)
    assert vigor_offset_to_rowcol(10.0, 20.0, size=320) == (165.0, 150.0)
    assert np.allclose(rowcol_to_vigor_offset(*vigor_offset_to_rowcol(7.0, -3.0, 512), 512), (7.0, -3.0))


def test_mercator_roundtrip_and_mpp():
    lat, lon = 40.7496417954, -73.981897008
    r, c = latlon_to_world_px(lat, lon, 20)
    lat2, lon2 = world_px_to_latlon(r, c, 20)
    assert np.allclose([lat2, lon2], [lat, lon], atol=1e-9)
    assert mercator_mpp(40.75, 20) * 640 / 640 == pytest.approx(0.1132, abs=2e-4)
    assert mercator_mpp(49.015, 18, scale=2) == pytest.approx(0.19583, abs=1e-5)


def _parse_vigor_line(line):
    f = line.split()
    pano = f[0].split(",")
    sat = f[1][len("satellite_") : -len(".png")].split("_")
    return (float(pano[1]), float(pano[2])), (float(sat[0]), float(sat[1])), float(f[2]), float(f[3])


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared/data not present")
def test_real_vigor_labels_agree_with_web_mercator():
    """Camera pixel from the label == Web-Mercator position of the pano relative to the tile."""
    errs = []
    for path in sorted(SHARED.glob("vigor_labels/*/same_area_balanced_*.txt")):
        for line in path.read_text().splitlines()[:50]:
            (plat, plon), (slat, slon), dr, dc = _parse_vigor_line(line)
            pr, pc = latlon_to_world_px(plat, plon, 20)
            sr, sc = latlon_to_world_px(slat, slon, 20)
            row, col = vigor_offset_to_rowcol(dr, dc)
            errs.append((row - 320 - (pr - sr), col - 320 - (pc - sc)))
    errs = np.abs(np.array(errs))
    assert len(errs) > 100
    assert errs.mean() < 2.0, errs.mean(axis=0)


# --- equirectangular camera ----------------------------------------------------------------


def test_equirect_north_on_centre_column_and_axes():
    cam = EquirectCamera(512, 1024)
    uv, ok = cam.project(torch.tensor([[0.0, 10.0, 0.0], [10.0, 0.0, 0.0], [0.0, -10.0, 0.0], [-10.0, 0, 0]]))
    assert ok.all()
    assert torch.allclose(uv[:, 1], torch.zeros(4), atol=1e-6)  # horizon row
    assert torch.allclose(uv[:3, 0], t(0.0, 0.5, 1.0), atol=1e-6)  # forward, right, behind (seam)
    assert uv[3, 0].item() == pytest.approx(-0.5)
    up, _ = cam.project(t(0.0, 1.0, 100.0)[None])
    down, _ = cam.project(t(0.0, 1.0, -100.0)[None])
    assert up[0, 1] < -0.98 and down[0, 1] > 0.98  # top row looks up


def test_equirect_rays_project_roundtrip_and_wrap():
    cam = EquirectCamera(64, 128)
    uv = cam.pixel_centres_uv()
    d = cam.rays(uv)
    assert torch.allclose(d.norm(dim=-1), torch.ones(64, 128), atol=1e-5)
    uv2, ok = cam.project(d * 7.0)
    assert ok.all()
    assert wrap_u(uv2[..., 0] - uv[..., 0]).abs().max() < 1e-5
    assert torch.allclose(uv2[..., 1], uv[..., 1], atol=1e-5)
    assert torch.allclose(cam.rays(uv + t(2.0, 0.0)), d, atol=1e-5)  # u and u + 2 are one direction


def _render_columns(points_sat, T, width):
    """Panorama column index of satellite-frame points seen from pose T (3-D, z kept)."""
    xy_g = T.inverse().apply(points_sat[None, :, :2])[0]
    p = torch.cat([xy_g, points_sat[:, 2:]], dim=-1)
    uv, _ = EquirectCamera.project(p)
    return torch.round((uv[:, 0] + 1) * width / 2 - 0.5).long() % width


@pytest.mark.parametrize("k", [1, 37, 128, 300, -45])
def test_rolling_panorama_equals_composing_yaw(k):
    W, H = 512, 256
    g = torch.Generator().manual_seed(1)
    pts = torch.cat([torch.randn(20, 2, generator=g) * 15, torch.randn(20, 1, generator=g)], -1)
    T = SE2.from_yaw_t(t(23.0), t(2.0, -1.0))
    cols = _render_columns(pts, T, W)
    pano = torch.zeros(1, H, W)
    pano[0, H // 2, cols] = torch.arange(1, 21, dtype=torch.float32)
    rolled = torch.roll(pano, shifts=-k, dims=-1)
    T_new = T @ SE2.from_yaw_t(t(roll_yaw_deg(k, W)), t(0.0, 0.0))
    cols_new = _render_columns(pts, T_new, W)
    assert torch.equal(rolled[0, H // 2, cols_new], torch.arange(1, 21, dtype=torch.float32))
    assert T_new.yaw_deg.item() == pytest.approx(float(wrap_deg_tensor(t(23.0 + 360.0 * k / W))), abs=1e-3)


# --- pinhole camera ------------------------------------------------------------------------

K_KITTI = torch.tensor([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])


def test_pinhole_projection_axes_and_validity():
    cam = PinholeCamera(K_KITTI, 375, 1242)
    uv, ok = cam.project(torch.tensor([[0.0, 10.0, 0.0], [1.0, 10.0, 0.0], [0.0, 10.0, -1.65], [0, -5.0, 0]]))
    assert ok[:3].all() and not ok[3]  # behind the camera is invalid
    assert torch.allclose(uv[0], K_KITTI[:2, 2], atol=1e-4)  # forward -> principal point
    assert uv[1, 0] > uv[0, 0]  # right -> larger u
    assert uv[2, 1] > uv[0, 1]  # down (road) -> larger v
    assert uv[2, 1].item() == pytest.approx(172.854 + 721.5377 * 1.65 / 10, abs=1e-3)
    far_left, ok2 = cam.project(t(-100.0, 10.0, 0.0)[None])
    assert not ok2[0]  # outside the image


def test_pinhole_rays_roundtrip_and_scaling():
    cam = PinholeCamera(K_KITTI, 375, 1242)
    uv = torch.tensor([[0.0, 0.0], [609.5, 172.8], [1241.0, 374.0]])
    uv2, ok = cam.project(cam.rays(uv) * 12.0)
    assert ok.all() and torch.allclose(uv2, uv, atol=1e-3)
    small = cam.scaled(375 // 3, 1242 // 3)
    p = t(2.0, 15.0, -1.0)[None]
    a, _ = cam.project(p)
    b, _ = small.project(p)
    assert torch.allclose((b + 0.5) * 3, a + 0.5, atol=1e-3)  # pixel-centre aware scaling
    n = cam.to_normalised(t(-0.5, -0.5)[None])
    assert torch.allclose(n, t(-1.0, -1.0)[None])


# --- BEV grid ------------------------------------------------------------------------------


def test_bev_grid_defaults_and_cells():
    g = BEVGrid()
    assert g.pitch == pytest.approx(71 / 40)
    c = g.cell_centres_m()
    assert torch.allclose(c[0, 0], t(-35.5, 35.5)) and torch.allclose(c[40, 40], t(35.5, -35.5))
    assert torch.allclose(c[20, 20], t(0.0, 0.0))
    assert torch.allclose(g.heights(), torch.linspace(-10, 10, 11))
    q = g.queries()
    assert q.shape == (41, 41, 11, 3) and torch.allclose(q[3, 5, 7], t(*c[3, 5].tolist(), g.heights()[7]))
    # the paper's mapping (x + 35.5) * 40 / 71
    assert g.metres_to_cell(t(1.0, 0.0))[1].item() == pytest.approx((1.0 + 35.5) * 40 / 71)
    xy = torch.randn(50, 2) * 30
    assert torch.allclose(g.cell_to_metres(g.metres_to_cell(xy)), xy, atol=1e-4)


def test_bev_grid_normalised_matches_grid_sample():
    g = BEVGrid(n=5, extent=2.0)
    field = torch.arange(25, dtype=torch.float32).reshape(1, 1, 5, 5)
    xy = g.cell_to_metres(t(1.0, 3.0))
    v = torch.nn.functional.grid_sample(field, g.to_normalised(xy).reshape(1, 1, 1, 2), align_corners=True)
    assert v.item() == pytest.approx(1 * 5 + 3)


def test_kitti_enu_heading_to_compass_yaw():
    from geosem.geometry import enu_heading_from_yaw, yaw_from_enu_heading

    assert float(yaw_from_enu_heading(0.0)) == pytest.approx(90.0)  # east
    assert float(yaw_from_enu_heading(math.pi / 2)) == pytest.approx(0.0)  # north
    assert float(yaw_from_enu_heading(math.pi)) == pytest.approx(-90.0)  # west
    assert float(yaw_from_enu_heading(-math.pi / 2)) == pytest.approx(-180.0)  # south
    for yaw in (-179.0, -45.0, 0.0, 33.0, 179.9):
        assert float(yaw_from_enu_heading(enu_heading_from_yaw(yaw))) == pytest.approx(yaw, abs=1e-9)

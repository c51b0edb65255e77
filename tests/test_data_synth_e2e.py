"""End to end on the synthetic `tiny` set, with the loader's outputs only: a ground pixel with a
valid depth target, lifted along its ray and carried into the tile by the loader's ground-truth
pose, lands on the same class in ``tgt_sat_sem`` (and paved points land low, buildings high)."""

from __future__ import annotations

import pytest
import torch
from data_fixtures import data_cfg

from geosem.data.build import build_dataset
from geosem.geometry import SE2, EquirectCamera, PinholeCamera, SatelliteCanvas

pytestmark = pytest.mark.slow
ALL = {"grd_depth", "grd_sem", "sat_height", "sat_sem"}
PAVED, BUILDING = 0, 1


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    from geosem.data.synth.generate import generate

    out = tmp_path_factory.mktemp("synth")
    generate("tiny", out, seed=0, progress=False)
    return out


def _rays(s) -> torch.Tensor:
    """Unit ray of every ground pixel, ``[Hg, Wg, 3]`` in the ground frame."""
    _, hg, wg = s["grd"].shape
    if s["camera"] == "equirect":
        return EquirectCamera.rays(EquirectCamera(hg, wg).pixel_centres_uv())
    v, u = torch.meshgrid(torch.arange(hg, dtype=torch.float32), torch.arange(wg, dtype=torch.float32),
                          indexing="ij")
    return PinholeCamera(s["K"], hg, wg).rays(torch.stack([u, v], -1))


def landing(s, yaw_offset_deg: float = 0.0) -> dict:
    """Per confident, valid ground pixel: its class, its height ``z`` (ground frame), and at its
    landing pixel the satellite class probabilities and height, exact and as the max over the
    3x3 neighbourhood (a facade point lies on the footprint edge, within a pixel)."""
    valid = s["tgt_grd_depth_valid"] & (s["tgt_grd_sem"].max(0).values > 0.9)
    p_grd = _rays(s)[valid] * s["tgt_grd_depth"][valid][:, None]
    T = SE2.from_yaw_t(s["gt_yaw_deg"] + yaw_offset_deg, s["gt_xy_m"])
    xy_sat = T.apply(p_grd[None, :, :2])[0]
    hs, ws = s["sat"].shape[1:]
    rc = SatelliteCanvas(hs, ws, float(s["sat_mpp"])).to_pixels(xy_sat).floor().long()
    inside = (rc[:, 0] >= 1) & (rc[:, 0] < hs - 1) & (rc[:, 1] >= 1) & (rc[:, 1] < ws - 1)
    r, c = rc[inside, 0], rc[inside, 1]
    maps = torch.cat([s["tgt_sat_sem"], s["tgt_sat_height"][None]], 0)
    near = torch.nn.functional.max_pool2d(maps[None], 3, stride=1, padding=1)[0]
    return {"cls": s["tgt_grd_sem"].argmax(0)[valid][inside], "z": p_grd[inside, 2],
            "sem": maps[:3, r, c], "sem3": near[:3, r, c], "h": maps[3, r, c], "h3": near[3, r, c]}


def _check(ds, n_min: int = 200):
    """Paved points land on paved pixels at road height; building points next to a building
    pixel that stands above the road; a 90-degree yaw error breaks the agreement."""
    hit, n_paved, n_bld, bld_hit, bld_wrong, n_bld_wrong = 0, 0, 0, 0, 0, 0
    for i in range(len(ds)):
        s = ds[i]
        a, w = landing(s), landing(s, yaw_offset_deg=90.0)
        paved, bld = a["cls"] == PAVED, a["cls"] == BUILDING
        n_paved, n_bld = n_paved + int(paved.sum()), n_bld + int(bld.sum())
        hit += int((a["sem"][PAVED, paved] > 0.5).sum())
        bld_hit += int(((a["sem3"][BUILDING, bld] > 0.5) & (a["h3"][bld] > 0.1)).sum())
        bw = w["cls"] == BUILDING
        n_bld_wrong += int(bw.sum())
        bld_wrong += int(((w["sem3"][BUILDING, bw] > 0.5) & (w["h3"][bw] > 0.1)).sum())
        if paved.sum() > 20:
            assert (a["z"][paved] + s["cam_height_m"]).abs().median() < 0.3  # the road is 2.5 m down
            assert a["h"][paved].median() < 0.1
    assert n_paved >= n_min and n_bld >= 20
    rate, rate_bld, rate_wrong = hit / n_paved, bld_hit / n_bld, bld_wrong / max(n_bld_wrong, 1)
    assert rate > 0.95, rate
    assert rate_bld > 0.8, rate_bld
    assert rate_bld - rate_wrong > 0.3, (rate_bld, rate_wrong)  # the check can fail: a wrong yaw breaks it
    return rate, rate_bld, rate_wrong


@pytest.mark.parametrize("split", ["test", "train"])
def test_vigor_unknown_orientation_lands_on_the_same_object(synth, split):
    torch.manual_seed(1)
    cfg = data_cfg(root=str(synth / "VIGOR"), grd_size=[32, 64], sat_size=[64, 64], orientation="unknown")
    ds = build_dataset(cfg, split, need_targets=ALL)
    assert len({float(ds[i]["gt_yaw_deg"]) for i in range(len(ds))}) > 2  # really rolled
    _check(ds)


def test_vigor_semi_positives_land_too(synth):
    cfg = data_cfg(root=str(synth / "VIGOR"), grd_size=[32, 64], sat_size=[64, 64], positives_only=False,
                   cities=["SynthA"])
    _check(build_dataset(cfg, "test", need_targets=ALL))


@pytest.mark.parametrize("mode", ["north_up", "heading_up"])
def test_kitti_pinhole_lands_on_the_same_object(synth, mode):
    cfg = data_cfg(dataset="kitti", root=str(synth / "KITTI"), grd_size=[48, 160], sat_size=[64, 64],
                   kitti_tile=mode, shift_range_m=10.0)
    ds = build_dataset(cfg, "test2", need_targets=ALL)
    _check(ds, n_min=100)

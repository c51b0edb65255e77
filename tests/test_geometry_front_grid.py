"""FG^2's KITTI BEV grid (``BEVGrid(front_only=True)``, geosem/geometry/grid.py): analytic cases of
the front half-grid -- only cells in front of the camera, forward = -row, right = +col -- and the
pinhole lifting seeing exactly those cells of a full grid."""

from __future__ import annotations

import pytest
import torch

from geosem.geometry import BEVGrid, PinholeCamera

KITTI = BEVGrid(n=41, extent=49.5, n_z=11, z_min=-12.5, z_max=12.5, front_only=True)


def test_fg2_kitti_grid_is_21_by_41_cells_in_front_of_the_camera():
    assert KITTI.shape == (21, 41) and KITTI.cells == 861 and KITTI.pitch == pytest.approx(99 / 40)
    xy = KITTI.cell_centres_m()
    assert xy.shape == (21, 41, 2)
    assert (xy[..., 1] >= 0).all()  # y (forward) never behind the camera
    torch.testing.assert_close(xy[0, :, 1], torch.full((41,), 49.5))  # row 0: farthest forward
    torch.testing.assert_close(xy[-1, :, 1], torch.zeros(41))  # last row: through the camera
    torch.testing.assert_close(xy[:, 0, 0], torch.full((21,), -49.5))  # col 0: farthest left
    torch.testing.assert_close(xy[:, -1, 0], torch.full((21,), 49.5))
    # FG^2's create_metric_grid(99, 41, only_front=True): linspace(-49.5, 0, 21) x linspace(-49.5, 49.5, 41)
    fwd = torch.linspace(49.5, 0.0, 21)
    torch.testing.assert_close(xy[:, 0, 1], fwd, atol=1e-5, rtol=0)
    q = KITTI.queries()
    assert q.shape == (21, 41, 11, 3)
    torch.testing.assert_close(q[0, 0, :, 2], torch.linspace(-12.5, 12.5, 11))  # heights +-12.5 m


def test_the_front_half_is_the_first_rows_of_the_full_grid():
    full = BEVGrid(n=41, extent=49.5, n_z=11, z_min=-12.5, z_max=12.5)
    torch.testing.assert_close(KITTI.cell_centres_m(), full.cell_centres_m()[:21])
    assert KITTI.pitch == full.pitch


def test_cells_metres_and_normalised_coordinates():
    assert KITTI.metres_to_cell(torch.tensor([0.0, 0.0])).tolist() == [20.0, 20.0]  # the camera
    assert KITTI.metres_to_cell(torch.tensor([0.0, 49.5])).tolist() == [0.0, 20.0]
    assert KITTI.metres_to_cell(torch.tensor([2.475, 2.475])).tolist() == pytest.approx([19.0, 21.0])
    norm = KITTI.to_normalised(torch.tensor([[-49.5, 49.5], [49.5, 0.0], [0.0, 24.75]]))
    torch.testing.assert_close(norm, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    flat, inside = KITTI.nearest_cell(torch.tensor([[0.0, 0.0], [0.0, 49.5], [0.0, -3.0], [1.0, 60.0]]))
    assert flat.tolist()[:2] == [20 * 41 + 20, 20] and inside.tolist() == [True, True, False, False]


def test_front_only_needs_an_odd_n():
    with pytest.raises(ValueError, match="odd model.grid.n"):
        BEVGrid(n=40, extent=49.5, front_only=True)


def test_a_front_camera_sees_only_the_front_half_of_a_full_grid():
    """KITTI's P_rect_02 at 364 x 1232: no query behind the camera projects into the image, and the
    front half-grid keeps every query the full grid had valid."""
    fx, cx, cy = 721.5377 * 1232 / 1242, 609.5593 * 1232 / 1242, 172.854 * 364 / 375
    K = torch.tensor([[fx, 0.0, cx], [0.0, 721.5377 * 364 / 375, cy], [0.0, 0.0, 1.0]])
    cam = PinholeCamera(K, 364, 1232)
    full = BEVGrid(n=41, extent=49.5, n_z=11, z_min=-12.5, z_max=12.5)
    _, valid_full = cam.project(full.queries())
    _, valid_front = cam.project(KITTI.queries())
    assert not valid_full[21:].any()  # rows behind the camera: never valid
    assert valid_front.sum() == valid_full.sum() > 0
    assert valid_front[0].any(-1)[20]  # straight ahead, 49.5 m: seen
    assert not valid_front[-1].any()  # the camera row (y = 0): Z = 0, not in front of the camera


def test_front_grid_visible_columns_beyond_the_radial_range():
    """docs/model.md (issue 25): a KITTI camera sees 361 of the 861 columns; 61 % of those have
    every visible query beyond GS-FG^2's 35 m radial range (so ell = 0 there)."""
    fx, cx, cy = 721.5377 * 1232 / 1242, 609.5593 * 1232 / 1242, 172.854 * 364 / 375
    K = torch.tensor([[fx, 0.0, cx], [0.0, 721.5377 * 364 / 375, cy], [0.0, 0.0, 1.0]])
    q = KITTI.queries()
    _, valid = PinholeCamera(K, 364, 1232).project(q)
    seen = valid.any(-1)
    far = ((q.norm(dim=-1) > 35.0) | ~valid).all(-1)
    assert int(seen.sum()) == 361
    assert float(far[seen].float().mean()) == pytest.approx(0.61, abs=0.01)

"""GeoSem geometry: the one home of every frame, axis, sign and pixel convention.

Nothing outside this package converts between frames by hand. The conventions (also in
``docs/conventions.md``) are:

Ground frame ``grd``
    Origin at the camera centre, metres. ``x`` points to the camera's right, ``y`` points
    forward (the direction seen by the centre column of a panorama / the optical axis of a
    pinhole camera projected on the ground plane), ``z`` points up. Heights ``z`` are
    relative to the camera (the road is at ``z = -camera_height``). For a north-aligned
    panorama the ground frame is east-north-up.

Satellite frame ``sat``
    Origin at the tile centre, metres, ``x`` east, ``y`` north, ``z`` up.

Yaw
    The compass heading of the ground frame's forward axis ``+y_grd`` in the satellite frame:
    0 = north, positive clockwise seen from above (90 = east). Degrees in the public API
    (``[-180, 180)``), radians inside tensors where a name says ``_rad``.

Pose ``T_sat_from_grd``
    ``p_sat = R(yaw) @ p_grd + t`` with ``t`` the camera position in the satellite frame and
    ``R(yaw) = [[cos, sin], [-sin, cos]]`` (a clockwise rotation by ``yaw``). Composition:
    ``T_a_from_b @ T_b_from_c -> T_a_from_c``. See :class:`SE2`.

Satellite canvas
    Continuous pixel coordinates ``(row, col)``: pixel index ``i`` covers ``[i, i + 1)`` and its
    centre is ``i + 0.5``; the tile centre is ``(H / 2, W / 2)``; rows grow south, columns grow
    east. ``east_m = (col - W / 2) * mpp``, ``north_m = -(row - H / 2) * mpp``. Normalised
    coordinates for ``grid_sample(align_corners=False)`` are ``2 * col / W - 1``. Resizing a
    tile from ``S0`` to ``S1`` pixels multiplies metres-per-pixel by ``S0 / S1``.

VIGOR labels
    A label ``(dr, dc)`` puts the camera at ``row = 320 + dr``, ``col = 320 - dc`` of the
    640-pixel tile (scaled by ``size / 640`` for other sizes). VIGOR-layout sets whose tiles are
    another reference size ``ref`` (DReSS: 224 px at zoom 18) count offsets in ``ref`` pixels:
    ``row = (ref / 2 + dr) size / ref``. A tile's metric width is ``ref`` Web-Mercator pixels at its
    zoom and latitude (:func:`tile_extent_m`).

KITTI headings
    oxts field 5 is an ENU heading (radians, 0 = east, counter-clockwise):
    ``yaw_deg = 90 - degrees(heading)`` (:func:`yaw_from_enu_heading`). The left colour camera
    sits ``(0.26, 1.08)`` m (right, forward) from the GPS/IMU (``KITTI_CAM_FROM_GPS_RF``).

Equirectangular camera
    Normalised image coordinates ``(u, v)`` in ``[-1, 1]`` (``grid_sample`` convention with
    ``align_corners=False``: pixel column ``j`` has centre ``u = (2 j + 1) / W - 1``). Azimuth
    ``phi = pi * u`` is measured clockwise from forward (the centre column, ``u = 0``, looks along
    ``+y_grd``; columns to the right look to the right). Elevation ``e = -pi / 2 * v`` (top row
    looks up). Direction ``d = (cos e sin phi, cos e cos phi, sin e)``. Horizontally the image
    wraps: ``u`` and ``u + 2`` are the same direction. Rolling a panorama with
    ``torch.roll(pano, shifts=-k, dims=-1)`` turns the camera right: the yaw grows by
    ``360 k / W`` degrees.

Pinhole camera
    OpenCV camera frame (``x`` right, ``y`` down, ``z`` forward) with ``p_cam = (x_grd, -z_grd,
    y_grd)``; pixel ``(u, v) = (fx X / Z + cx, fy Y / Z + cy)`` with pixel centres at integers
    (OpenCV / KITTI); a point is valid when ``Z > 0`` and it falls inside the image.

BEV query grid
    ``n`` cells per axis (41) whose centres span ``[-extent, extent]`` (35.5 m): pitch
    ``2 extent / (n - 1)`` = 71/40 m. Grid arrays are ``[row, col]`` with row 0 the farthest
    forward (north for a north-aligned camera) and col 0 the farthest left:
    ``x = -extent + col * pitch``, ``y = extent - row * pitch``; a metric coordinate maps to the
    continuous grid coordinate ``col = (x + extent) / pitch`` (the paper's ``(x + 35.5) 40 / 71``).
    Heights: ``n_z`` (11) samples over ``[z_min, z_max]`` ([-10, 10] m relative to the camera).
"""

from geosem.geometry.cameras import EquirectCamera, PinholeCamera, roll_yaw_deg
from geosem.geometry.canvas import (
    KITTI_CAM_FROM_GPS_RF,
    SatelliteCanvas,
    enu_heading_from_yaw,
    latlon_to_world_px,
    mercator_mpp,
    tile_extent_m,
    vigor_offset_to_rowcol,
    wrap_deg,
    yaw_from_enu_heading,
)
from geosem.geometry.grid import BEVGrid
from geosem.geometry.se2 import SE2

__all__ = [
    "KITTI_CAM_FROM_GPS_RF",
    "SE2",
    "BEVGrid",
    "enu_heading_from_yaw",
    "yaw_from_enu_heading",
    "EquirectCamera",
    "PinholeCamera",
    "SatelliteCanvas",
    "latlon_to_world_px",
    "mercator_mpp",
    "roll_yaw_deg",
    "tile_extent_m",
    "vigor_offset_to_rowcol",
    "wrap_deg",
]

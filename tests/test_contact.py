"""cloudaug.depth.contact: the road plane of a depth map and moving pixels snapped to where
they stand, against an analytic road with a box standing on it (ray-cast exactly)."""
from __future__ import annotations

import numpy as np

from cloudaug.depth.contact import plane_depth, road_plane, snap_to_road
from cloudaug.geometry import Camera, pixel_rays

H_CAM = 1.5                 # camera height above the road (m)
CAM = Camera.from_fov(640, 240, 90.0)
SKY = 300.0


def _road_normal(pitch_deg: float) -> np.ndarray:
    """The road's normal in the camera frame (y down) of a camera pitched down by pitch_deg."""
    a = np.radians(pitch_deg)
    return np.array([0.0, np.cos(a), np.sin(a)])


def _scene(box_z: float, box_x: tuple[float, float] = (-1.0, 1.5), box_h: float = 1.6):
    """Depth of a flat road seen from H_CAM (no pitch) with a box's vertical face at depth
    box_z, across box_x, from the road up to box_h; returns (depth, box mask)."""
    rays = pixel_rays(CAM)
    depth = np.minimum(plane_depth(np.array([0.0, 1.0, 0.0]), H_CAM, CAM), SKY)
    x, y = rays[..., 0] * box_z, rays[..., 1] * box_z        # where each ray crosses z = box_z
    box = (x >= box_x[0]) & (x <= box_x[1]) & (y <= H_CAM) & (y >= H_CAM - box_h) & (depth >= box_z)
    depth[box] = box_z
    return depth.astype(np.float32), box


def test_road_plane_recovers_the_camera_height_and_pitch():
    for pitch in (0.0, 4.0):
        n_true = _road_normal(pitch)
        depth = np.minimum(plane_depth(n_true, H_CAM, CAM), SKY).astype(np.float32)
        n, d = road_plane(depth, CAM)
        assert abs(d - H_CAM) < 0.01
        assert np.degrees(np.arccos(min(1.0, float(n @ n_true)))) < 0.2
        # scale-free: twice the depth, twice the height
        assert abs(road_plane(2 * depth, CAM)[1] - 2 * H_CAM) < 0.02
    # no road in view (a wall everywhere): no plane
    assert road_plane(np.full((CAM.height, CAM.width), 8.0, np.float32), CAM) is None


def test_a_misread_standing_box_gets_the_depth_where_it_meets_the_road():
    true, box = _scene(10.0)
    for wrong in (25.0, 4.0):                  # read too far (moving with us) and too near
        depth = true.copy()
        depth[box] = wrong
        out = snap_to_road(depth, box, CAM)
        err = np.abs(out[box] - 10.0) / 10.0
        assert err.max() < 0.03, err.max()     # one row of the contact: ~2 % at 10 m here
        assert np.array_equal(out[~box], depth[~box])      # nothing outside the mask moves
    # a masked patch of road stays on the road: its own contact is the row just below it
    road = true.copy()
    patch = np.zeros_like(box)
    patch[200:210, 100:120] = True
    assert np.abs(snap_to_road(road, patch, CAM)[patch] - road[patch]).max() / road[patch].min() < 0.03


def test_a_box_whose_bottom_is_out_of_view_keeps_its_depth():
    true, box = _scene(2.0, box_x=(-3.0, 3.0))     # so near that it covers the image's bottom rows
    assert box[-1].any()
    depth = true.copy()
    depth[box] = 7.0
    out = snap_to_road(depth, box, CAM)
    reach_bottom = box & np.flipud(np.cumprod(np.flipud(box), axis=0).astype(bool))
    assert np.array_equal(out[reach_bottom], depth[reach_bottom])

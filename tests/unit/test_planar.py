"""Tests of zf3d.planar: monocular positions on the tank plane, with and without refraction."""

import numpy as np
import pandas as pd
import pytest

from zf3d.camera import Camera
from zf3d.errors import Zf3dError
from zf3d.planar import params_with_defaults, to_plane, tracks_on_plane
from zf3d.refraction import Interface

K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])


def _camera(water: bool) -> Camera:
    """Camera 600 mm above the floor z = 0 of a world with z up, slightly tilted."""
    a = np.radians(8.0)
    # camera z (optical axis) = world -z (down), tilted about x
    R = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]]) @ np.array(
        [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    )
    C = np.array([140.0, 120.0, 600.0])
    iface = Interface([0, 0, 150.0], [0, 0, 1.0], 1.0, 1.333, 0.0) if water else None
    return Camera("top", K, [-0.1, 0.02, 0, 0, 0], R, -R @ C, (1280, 1024), interface=iface)


@pytest.mark.parametrize("water", [False, True])
@pytest.mark.parametrize("z_mm", [0.0, 20.0])
def test_plane_points_round_trip(water, z_mm):
    cam = _camera(water)
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [280, 240], (50, 2))
    pts = np.column_stack([xy, np.full(len(xy), z_mm)])
    px = cam.project(pts)
    back = to_plane(cam, px, z_mm)
    np.testing.assert_allclose(back, xy, atol=1e-4)
    if water:  # ignoring the refraction would put the fish elsewhere
        dry = to_plane(Camera("top", cam.K, cam.dist, cam.R, cam.t, cam.image_size), px, z_mm)
        assert np.abs(dry - xy).max() > 5.0


def test_tracks_on_plane_keeps_rows_and_marks_misses():
    cam = _camera(False)
    px = cam.project(np.array([[100.0, 100, 0], [150, 80, 0]]))
    t = pd.DataFrame(
        {"frame": [1, 0, 0], "id": [0, 0, 1], "x": [px[0, 0], px[1, 0], np.nan],
         "y": [px[0, 1], px[1, 1], np.nan], "n_in_blob": [1, 2, 0], "coasting": [0, 0, 1]}
    )  # fmt: skip
    out = tracks_on_plane(t, cam, "board:floor")
    assert out[["frame", "id"]].values.tolist() == [[0, 0], [0, 1], [1, 0]]
    np.testing.assert_allclose(out.iloc[0][["x", "y"]].to_numpy(float), [150, 80], atol=1e-6)
    assert out.iloc[1][["x", "y"]].isna().all() and out["n_in_blob"].tolist() == [2, 0, 1]


def test_plane_needs_a_world_frame_and_good_params():
    t = pd.DataFrame({"frame": [0], "id": [0], "x": [640.0], "y": [512.0]})
    with pytest.raises(Zf3dError, match="world"):
        tracks_on_plane(t, _camera(False), "camera:top")
    with pytest.raises(Zf3dError, match="unknown"):
        params_with_defaults({"height": 3})
    with pytest.raises(Zf3dError, match="z_mm"):
        params_with_defaults({"z_mm": "low"})

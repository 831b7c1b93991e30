"""Refraction at flat interfaces: Snell's law, projection, back-projection, triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from zf3d.camera import Camera, CameraGroup, triangulate_rays
from zf3d.errors import Zf3dError
from zf3d.io.calibration import read_calibration, write_calibration
from zf3d.refraction import Interface, refract, refraction_points

K = np.array([[1200.0, 0, 640], [0, 1200.0, 512], [0, 0, 1]])


def _top_camera(n_inner=1.333, glass_mm=0.0, dist=(-0.1, 0.03, 0.001, -0.001, 0.0)):
    """Camera 400 mm above the water surface z = 0, looking down (+z is depth)."""
    R = np.diag([1.0, 1.0, 1.0])  # camera z axis = world +z: looking down into the water
    C = np.array([145.0, 145.0, -400.0])
    iface = Interface([0, 0, 0], [0, 0, -1], 1.0, n_inner, glass_mm)
    return Camera("top", K, dist, R, -R @ C, (1280, 1024), interface=iface)


def _front_camera(glass_mm=0.0):
    """Camera in front of the glass y = 290 mm, looking along -y."""
    R = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # x right, y = world z (down), z = -y
    C = np.array([145.0, 800.0, 75.0])
    iface = Interface([0, 290, 0], [0, 1, 0], 1.0, 1.333, glass_mm)
    return Camera("front", K, [-0.08, 0.02, 0, 0, 0], R, -R @ C, (1280, 1024), interface=iface)


def _water_points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([10, 10, 10], [280, 280, 145], size=(n, 3))


def test_refract_snell_and_tir():
    d = np.array([np.sin(0.5), 0.0, -np.cos(0.5)])
    t = refract(d, [0, 0, 1], 1.0, 1.333)
    assert np.isclose(np.linalg.norm(t), 1.0)
    assert np.isclose(np.sin(0.5), 1.333 * np.hypot(t[0], t[1]))
    assert np.isnan(refract(np.array([np.sin(1.2), 0, -np.cos(1.2)]), [0, 0, 1], 1.333, 1.0)).all()


@pytest.mark.parametrize("glass_mm", [0.0, 8.0])
@pytest.mark.parametrize("make", [_top_camera, _front_camera])
def test_project_backproject_round_trip(make, glass_mm):
    cam = make(glass_mm=glass_mm)
    X = _water_points()
    px = cam.project(X)
    assert np.isfinite(px).all()
    o, d = cam.rays(px)
    # The point lies on the returned ray, and the ray starts on the interface.
    along = np.einsum("ni,ni->n", X - o, d)
    dist = np.linalg.norm(X - o - along[:, None] * d, axis=1)
    assert dist.max() < 1e-6
    assert (along > 0).all()
    iface = cam.interface
    inner = iface.point - iface.oriented_normal(cam.center) * glass_mm
    np.testing.assert_allclose((o - inner) @ iface.normal, 0.0, atol=1e-9)


def test_analytic_straight_down():
    """Camera straight above the surface: a point at depth h, offset x, per Snell's law."""
    cam = _top_camera(dist=np.zeros(5))
    C, H = cam.center, 400.0
    h, x = 100.0, 150.0
    X = np.array([[C[0] + x, C[1], h]])
    # Independent solution: bisection on the crossing distance s in the 2-D problem.
    lo, hi = 0.0, x
    for _ in range(200):
        s = 0.5 * (lo + hi)
        sin_a = s / np.hypot(s, H)
        sin_w = sin_a / 1.333
        reach = s + h * sin_w / np.sqrt(1 - sin_w**2)
        lo, hi = (s, hi) if reach < x else (lo, s)
    q = refraction_points(C, X, cam.interface)
    np.testing.assert_allclose(q[0], [C[0] + s, C[1], 0.0], atol=1e-9)
    # The pixel is where the air ray to the crossing lands: u = cx + f * s / H.
    px = cam.project(X)[0]
    np.testing.assert_allclose(px, [640 + 1200 * s / H, 512], atol=1e-7)
    # Snell's law holds at the crossing.
    a = np.arctan2(s, H)
    w = np.arctan2(x - s, h)
    assert np.isclose(np.sin(a), 1.333 * np.sin(w), atol=1e-12)


def test_equal_indices_is_pinhole():
    cam = _top_camera(n_inner=1.0)
    X = _water_points()
    np.testing.assert_allclose(cam.project(X), cam.project_pinhole(X), atol=1e-7)
    px = cam.project(X)
    o, d = cam.rays(px)
    _, d0 = cam.rays_pinhole(px)
    np.testing.assert_allclose(d, d0, atol=1e-12)


def test_triangulate_two_refracting_cameras():
    group = CameraGroup([_top_camera(), _front_camera(glass_mm=6.0)])
    X = _water_points(300, seed=3)
    o, d = group.rays(group.project(X))
    pts, _ = triangulate_rays(o, d)
    assert np.abs(pts - X).max() < 1e-6
    # The pinhole model is far off on the same pixels.
    o0, d0 = group.pinhole().rays(group.project(X))
    assert np.median(np.linalg.norm(triangulate_rays(o0, d0)[0] - X, axis=1)) > 1.0


def test_points_on_camera_side_project_directly():
    cam = _top_camera()
    X = np.array([[100.0, 120.0, -50.0], [np.nan, 0, 0]])
    px = cam.project(X)
    np.testing.assert_allclose(px[0], cam.project_pinhole(X[:1])[0])
    assert np.isnan(px[1]).all()


def test_serialisation_round_trip(tmp_path):
    group = CameraGroup([_top_camera(), _front_camera(glass_mm=6.0)], world="tank")
    write_calibration(group, tmp_path / "calibration.yaml")
    text = (tmp_path / "calibration.yaml").read_text()
    assert "version: 1" in text and "interface:" in text
    back = read_calibration(tmp_path / "calibration.yaml")
    X = _water_points(50)
    np.testing.assert_allclose(back.project(X), group.project(X), atol=1e-6)
    assert back["front"].interface.glass_mm == 6.0
    assert back["top"].interface.n_inner == 1.333


def test_with_interfaces_and_bad_input():
    group = CameraGroup([_top_camera().pinhole(), _front_camera().pinhole()])
    g2 = group.with_interfaces({"top": {"point": [0, 0, 0], "normal": [0, 0, 1]}})
    assert g2["top"].interface is not None and g2["front"].interface is None
    assert group["top"].interface is None
    with pytest.raises(Zf3dError, match="unknown view"):
        group.with_interfaces({"side": {"point": [0, 0, 0], "normal": [0, 0, 1]}})
    with pytest.raises(Zf3dError, match="normal"):
        group.with_interfaces({"top": {"point": [0, 0, 0], "normal": [0, 0, 0]}})
    with pytest.raises(Zf3dError, match="point"):
        group.with_interfaces({"top": {"normal": [0, 0, 1]}})

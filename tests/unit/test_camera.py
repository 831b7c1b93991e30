import numpy as np
import pytest

from zf3d.camera import Camera, CameraGroup, closest_point_to_rays, ray_distance
from zf3d.errors import Zf3dError


def _points(rng, n=50):
    return rng.uniform([-120, -120, 500], [120, 120, 650], size=(n, 3))


def test_project_then_rays_round_trip(stereo_group):
    rng = np.random.default_rng(0)
    X = _points(rng)
    for cam in stereo_group.cameras:
        px = cam.project(X)
        o, d = cam.rays(px)
        # The world point lies on its ray.
        along = np.einsum("ij,ij->i", X - o, d)
        dist = np.linalg.norm(X - (o + along[:, None] * d), axis=1)
        assert dist.max() < 1e-6


def test_triangulate_dlt_and_rays_recover_points(stereo_group):
    rng = np.random.default_rng(1)
    X = _points(rng)
    px = stereo_group.project(X)
    assert px.shape == (2, len(X), 2)
    np.testing.assert_allclose(stereo_group.triangulate(px), X, atol=1e-6)
    o, d = stereo_group.rays(px)
    np.testing.assert_allclose(closest_point_to_rays(o, d), X, atol=1e-6)
    err = stereo_group.reprojection_error(X, px)
    assert np.nanmax(err) < 1e-6


def test_missing_view_gives_nan(stereo_group):
    X = np.array([[0.0, 0, 550], [10, 10, 560]])
    px = stereo_group.project(X)
    px[1, 0] = np.nan
    out = stereo_group.triangulate(px)
    assert np.isnan(out[0]).all()
    np.testing.assert_allclose(out[1], X[1], atol=1e-6)


def test_points_behind_camera_are_nan(stereo_group):
    px = stereo_group["top"].project(np.array([[0.0, 0.0, -100.0]]))
    assert np.isnan(px).all()


def test_ray_distance_known_case():
    o1, d1 = np.zeros(3), np.array([1.0, 0, 0])
    o2, d2 = np.array([0.0, 0, 5]), np.array([0.0, 1, 0])
    assert ray_distance(o1, d1, o2, d2) == pytest.approx(5.0)
    assert ray_distance(o1, d1, np.array([0.0, 3, 0]), d1) == pytest.approx(3.0)


def test_dict_round_trip(stereo_group):
    back = CameraGroup.from_dict(stereo_group.to_dict())
    assert back.names == ["top", "front"]
    X = np.array([[5.0, -7, 580]])
    np.testing.assert_allclose(back.project(X), stereo_group.project(X), atol=1e-6)


def test_bad_shapes_raise(stereo_group):
    with pytest.raises(Zf3dError):
        stereo_group["top"].project(np.zeros((3, 2)))
    with pytest.raises(Zf3dError):
        stereo_group["side"]
    with pytest.raises(Zf3dError):
        Camera.from_dict("x", {"R": np.eye(3).tolist()})

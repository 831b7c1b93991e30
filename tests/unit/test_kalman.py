import numpy as np
import pytest

from zf3d.kalman import CVKalman, fit_noise


def test_batched_start_and_update_are_the_per_track_ones():
    rng = np.random.default_rng(0)
    a, b = CVKalman(4, 0.5), CVKalman(4, 0.5)
    z0, z1 = rng.normal(size=(4, 3)), rng.normal(size=(4, 3))
    R = np.tile(np.eye(3) * 0.3, (4, 1, 1))
    idx = np.arange(4)
    for k in idx:
        a.start(k, z0[k], R[k], 2.0)
    b.start_many(idx, z0, R, 2.0)
    a.predict(idx)
    b.predict(idx)
    for k in idx:
        a.update(k, z1[k], R[k])
    d, logdet = b.update_many(idx, z1, R)
    np.testing.assert_allclose(b.x, a.x, atol=1e-12)
    np.testing.assert_allclose(b.P, a.P, atol=1e-12)
    assert d.shape == logdet.shape == (4,)
    # A gross outlier moves the state only by Huber's share of its innovation.
    c = CVKalman(1, 0.5)
    c.start_many(np.array([0]), np.zeros((1, 3)), R[:1], 2.0)
    c.predict(np.array([0]))
    full = CVKalman(1, 0.5)
    full.start_many(np.array([0]), np.zeros((1, 3)), R[:1], 2.0)
    full.predict(np.array([0]))
    far = np.array([[100.0, 0.0, 0.0]])
    c.update_many(np.array([0]), far, R[:1], huber_k=3.0)
    full.update_many(np.array([0]), far, R[:1])
    assert 0 < c.x[0, 0] < 0.2 * full.x[0, 0]


def _random_accel_tracks(rng, accel, noise, n_tracks=5, n=400, fps=30.0):
    """White-noise-acceleration tracks (mm) and their noisy measurements, 10 % missing."""
    dt = 1.0 / fps
    points = []
    for _ in range(n_tracks):
        a = rng.normal(0.0, accel, (n, 3))
        v = np.array([30.0, 0.0, 0.0]) + np.cumsum(a * dt, axis=0)
        x = np.cumsum(v * dt, axis=0)
        m = x + rng.normal(0.0, noise, x.shape)
        m[rng.random(n) < 0.1] = np.nan
        m[50] += 30.0  # one wrong association per track
        points.append(m)
    return points, [np.tile(np.eye(3), (n, 1, 1)) for _ in points]


@pytest.mark.parametrize("accel, noise", [(200.0, 2.0), (1000.0, 3.0)])
def test_fit_noise_recovers_the_acceleration_and_the_measurement_noise(accel, noise):
    points, covs = _random_accel_tracks(np.random.default_rng(0), accel, noise)
    fit = fit_noise(points, covs, 30.0)
    assert fit.accel_sigma_mm_s2 == pytest.approx(accel, rel=0.15)
    assert fit.measurement_scale == pytest.approx(noise**2, rel=0.2)
    assert fit.n_measurements == sum(np.isfinite(p).all(axis=1).sum() for p in points)


def test_fit_noise_never_shrinks_the_stated_covariances():
    # 0.5 mm of noise against covariances that say 1 mm: the scale stays 1.
    points, covs = _random_accel_tracks(np.random.default_rng(1), 500.0, 0.5)
    fit = fit_noise(points, covs, 30.0)
    assert fit.measurement_scale == 1.0
    assert fit.accel_sigma_mm_s2 == pytest.approx(500.0, rel=0.2)
    with pytest.raises(ValueError, match="too few to fit"):
        fit_noise([np.full((5, 3), np.nan)], [np.tile(np.eye(3), (5, 1, 1))], 30.0)
    # An evenly spaced subset of the chunks gives about the same fit.
    sub = fit_noise(points, covs, 30.0, chunk=200, max_chunks=4)
    assert sub.n_measurements < 0.5 * fit.n_measurements
    assert sub.accel_sigma_mm_s2 == pytest.approx(fit.accel_sigma_mm_s2, rel=0.3)

import numpy as np
import pytest

from zf3d.smooth import smooth_track


def _truth(n=240, fps=30.0):
    t = np.arange(n) / fps
    return np.column_stack([60 * np.sin(t), 40 * np.cos(0.7 * t), 550 + 10 * t])


def test_smoother_reduces_noise_and_bridges_gaps():
    rng = np.random.default_rng(0)
    true = _truth()
    meas = true + rng.normal(0, 1.0, true.shape)
    meas[100:110] = np.nan
    res = smooth_track(meas, 30.0, measurement_sigma_mm=1.0, accel_sigma_mm_s2=500.0)
    err = np.linalg.norm(res.positions - true, axis=1)
    raw = np.linalg.norm(meas - true, axis=1)
    assert np.median(err) < 0.8 * np.nanmedian(raw)
    assert err[100:110].max() < 3.0  # the gap is bridged by the motion prior
    # Covariance grows inside the gap.
    assert res.sigma[105] > 2 * np.median(res.sigma)
    # Velocities in mm/s match the truth's derivative.
    v_true = np.gradient(true, 1 / 30.0, axis=0)
    assert np.median(np.linalg.norm(res.velocities - v_true, axis=1)) < 15.0


def test_robust_noise_limits_an_outlier():
    rng = np.random.default_rng(1)
    true = _truth(n=120)
    meas = true + rng.normal(0, 0.5, true.shape)
    meas[60] += [60.0, 0, 0]
    huber = smooth_track(meas, 30.0, robust="huber", accel_sigma_mm_s2=500.0)
    plain = smooth_track(meas, 30.0, robust="none", accel_sigma_mm_s2=500.0)
    e_h = np.linalg.norm(huber.positions[60] - true[60])
    e_p = np.linalg.norm(plain.positions[60] - true[60])
    assert e_h < 0.5 * e_p


def test_fixed_lag_matches_batch_and_never_looks_past_the_lag():
    from zf3d.smooth import smooth_track, smooth_track_fixed_lag

    rng = np.random.default_rng(0)
    t = np.arange(240) / 30.0
    truth = np.column_stack([60 * np.sin(t), 40 * np.cos(0.7 * t), 550 + 10 * t])
    meas = truth + rng.normal(0.0, 1.0, truth.shape)
    meas[100:110] = np.nan  # a gap bridged by the motion prior
    batch = smooth_track(meas, 30.0)
    lag = smooth_track_fixed_lag(meas, 30.0, 0.5)
    assert np.isfinite(lag.positions).all() and np.isfinite(lag.covariances).all()
    assert np.abs(lag.positions - batch.positions).max() < 0.5  # mm, a 15-frame lag
    # Each frame's covariance as it leaves the window: what the batch smoother says where
    # 15 later frames hold about all the information (not just before the gap, nor at the
    # end, where the window is the whole future).
    inner = np.r_[20:85, 125:200]
    np.testing.assert_allclose(lag.sigma[inner], batch.sigma[inner], rtol=0.05)
    assert lag.sigma[105] > 2 * np.median(lag.sigma)
    np.testing.assert_allclose(lag.covariances, np.swapaxes(lag.covariances, 1, 2))
    # causal: a change at frame 200 leaves every frame before 200 - lag untouched
    moved = meas.copy()
    moved[200] += 50.0
    again = smooth_track_fixed_lag(moved, 30.0, 0.5)
    np.testing.assert_array_equal(again.positions[:185], lag.positions[:185])
    assert np.abs(again.positions[185:] - lag.positions[185:]).max() > 0.1
    with pytest.raises(ValueError, match="lag_s"):
        smooth_track_fixed_lag(meas, 30.0, 0.0)


def test_covariances_are_the_marginals_and_keep_the_measurement_shape():
    rng = np.random.default_rng(2)
    true = _truth(n=120)
    meas = true + rng.normal(0, 0.5, true.shape)
    # Frames 40-59 seen by one camera only: long along its ray (here the z axis).
    ray = np.diag([0.25, 0.25, 100.0**2])
    cov_in = np.tile(np.eye(3) * 0.25, (len(meas), 1, 1))
    cov_in[40:60] = ray
    res = smooth_track(meas, 30.0, covariances=cov_in, accel_sigma_mm_s2=500.0, robust="none")
    cov = res.covariances
    assert cov.shape == (120, 3, 3) and np.isfinite(cov).all()
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-12)
    assert (np.linalg.eigvalsh(cov) > 0).all()
    np.testing.assert_allclose(res.sigma, np.sqrt(np.trace(cov, axis1=1, axis2=2) / 3))
    # Inside the one-view stretch the motion prior bounds z, but far less than x and y.
    mid = cov[50]
    assert mid[2, 2] > 10 * max(mid[0, 0], mid[1, 1])
    assert cov[10, 2, 2] < 0.3 and mid[2, 2] > 5 * cov[10, 2, 2]
    # Without marginals the covariances are NaN, and so is sigma.
    none = smooth_track(meas, 30.0, covariance=False)
    assert np.isnan(none.covariances).all() and np.isnan(none.sigma).all()


def _merged_pair(n=90, merge=range(35, 60), seed=0):
    """Two fish 8 mm apart in z, swimming side by side with a common wobble in z.

    Returns the truths (2, n, 3), noisy points (NaN inside ``merge``) and, inside the merge,
    each fish's own ray along z (a top view: x, y) and one shared ray along y through the
    pair's mean (a front view that sees one blob: mean x, mean z).
    """
    from zf3d.smooth import RayObservation

    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    base = np.column_stack([40 * np.sin(t), 10 * t, 6 * np.sin(4 * t)])
    truth = np.stack([base, base + [0.0, 3.0, 8.0]])
    pts = truth + rng.normal(0, 0.3, truth.shape)
    pts[:, list(merge)] = np.nan
    own, shared = [], []
    for k in merge:
        for i in range(2):
            own.append(
                RayObservation([(i, k)], truth[i, k] - [0, 0, 50], np.array([0, 0, 1.0]), 0.3)
            )
        mean = truth[:, k].mean(axis=0)
        shared.append(
            RayObservation([(0, k), (1, k)], mean - [0, 50, 0], np.array([0, 1.0, 0]), 0.3)
        )
    return truth, pts, own, shared


def test_joint_smoothing_of_unrelated_tracks_is_smoothing_each():
    from zf3d.smooth import smooth_joint

    truth, pts, _, _ = _merged_pair(merge=range(0))
    joint = smooth_joint(list(pts), 30.0, accel_sigma_mm_s2=500.0)
    for i in range(2):
        alone = smooth_track(pts[i], 30.0, accel_sigma_mm_s2=500.0)
        np.testing.assert_allclose(joint[i].positions, alone.positions, atol=1e-9)
        np.testing.assert_allclose(joint[i].covariances, alone.covariances, atol=1e-9)


def test_a_shared_detection_places_the_pair_and_the_motion_spreads_it():
    from dataclasses import replace

    from zf3d.smooth import smooth_joint

    merge = range(35, 60)
    truth, pts, own, shared = _merged_pair(merge=merge)
    res = smooth_joint(list(pts), 30.0, rays=own + shared, accel_sigma_mm_s2=500.0)
    err = np.array([np.abs(r.positions[merge, 2] - truth[i, merge, 2]) for i, r in enumerate(res)])
    # the blob's centre fixes the pair's mean z, the motion through the merge their 8 mm
    assert err.max() < 1.0
    # The same detection taken as each fish's own measurement puts both at the centre.
    alone = [replace(o, members=[m]) for o in shared for m in o.members]
    naive = smooth_joint(list(pts), 30.0, rays=own + alone, accel_sigma_mm_s2=500.0)
    err_naive = np.array(
        [np.abs(r.positions[merge, 2] - truth[i, merge, 2]) for i, r in enumerate(naive)]
    )
    assert np.median(err_naive) > 3.0 and np.median(err) < 0.2 * np.median(err_naive)


def test_a_detection_that_is_not_the_fish_pulls_little():
    from zf3d.smooth import RayObservation, smooth_joint

    truth, pts, _, _ = _merged_pair(merge=range(0))
    k = 45
    pts[0, k] = np.nan
    # its own detection in one view, and in the other a detection 15 mm away (another fish)
    rays = [
        RayObservation([(0, k)], truth[0, k] - [0, 0, 50], np.array([0, 0, 1.0]), 0.3),
        RayObservation([(0, k)], truth[0, k] + [0, -50, 15], np.array([0, 1.0, 0]), 0.3),
    ]
    e = {}
    for robust in ("huber", "none"):
        r = smooth_joint([pts[0]], 30.0, rays=rays, robust=robust, accel_sigma_mm_s2=500.0)[0]
        e[robust] = np.linalg.norm(r.positions[k] - truth[0, k])
    assert e["huber"] < 0.3 * e["none"]

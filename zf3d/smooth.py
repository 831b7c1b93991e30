"""Factor-graph smoothing of 3D tracks with GTSAM (the only module that imports gtsam).

Per fish, one position ``x_k`` (``Point3``, mm) and one velocity ``v_k`` (``Point3``, mm/s)
per frame. Factors, in the order of GTSAM's examples:

- noise models: robust (Huber / Cauchy) isotropic noise on measurements, so a wrong
  cross-view association pulls little; a white-noise-acceleration motion model;
- graph: a prior on each triangulated point (with its covariance); a white-noise-on-
  acceleration motion factor (``WnoaMotionFactorPoint3``: ``x_{k+1} = x_k + v_k dt``,
  ``v_{k+1} = v_k`` with the exact discrete covariance ``q [[dt^3/3, dt^2/2], [dt^2/2,
  dt]]`` of spectral density ``q``) between consecutive frames, so gaps are bridged by
  the motion prior;
- initial values: measurements interpolated over gaps, finite-difference velocities;
- optimizer: Levenberg-Marquardt; marginal covariances of the positions (in the fixed-lag
  mode, each frame's as it leaves the window).

:func:`smooth_track` solves the whole track at once (offline). :func:`smooth_track_fixed_lag`
streams it through GTSAM's ``BatchFixedLagSmoother``: the same factors, and each frame's
position is final once ``lag`` later frames have been seen, for online use.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X

log = logging.getLogger(__name__)


@dataclass
class SmoothResult:
    """Smoothed track of one fish over consecutive frames.

    Attributes
    ----------
    positions : ndarray, shape (n_frames, 3)
        mm.
    velocities : ndarray, shape (n_frames, 3)
        mm/s.
    covariances : ndarray, shape (n_frames, 3, 3)
        Marginal covariance of each position, mm^2 (NaN if not computed).
    """

    positions: np.ndarray
    velocities: np.ndarray
    covariances: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """sqrt of the mean marginal position variance, shape (n_frames,), mm."""
        return np.sqrt(np.trace(self.covariances, axis1=1, axis2=2) / 3.0)


def _marginals(graph, values, keys: list[int]) -> np.ndarray:
    """Marginal covariances (len(keys), 3, 3) of the ``Point3`` keys; NaN if indeterminate."""
    out = np.full((len(keys), 3, 3), np.nan)
    try:
        marg = gtsam.Marginals(graph, values)
        for i, key in enumerate(keys):
            out[i] = marg.marginalCovariance(key)
    except RuntimeError as exc:  # indeterminate system: keep NaN, say so
        log.warning("marginal covariances unavailable: %s", exc)
    return out


def _measurement_noise(covariances, sigma_mm: float, robust: str, robust_k: float):
    """Frame index -> robust noise model of that frame's triangulated point."""
    if robust == "huber":
        kernel = gtsam.noiseModel.mEstimator.Huber.Create(robust_k)
    elif robust == "cauchy":
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k)
    else:
        kernel = None
    isotropic = gtsam.noiseModel.Isotropic.Sigma(3, sigma_mm)

    def noise(k: int):
        base = isotropic
        if covariances is not None and np.isfinite(covariances[k]).all():
            base = gtsam.noiseModel.Gaussian.Covariance(covariances[k])
        return base if kernel is None else gtsam.noiseModel.Robust.Create(kernel, base)

    return noise


def smooth_track(
    points: np.ndarray,
    fps: float,
    covariances: np.ndarray | None = None,
    measurement_sigma_mm: float = 1.0,
    accel_sigma_mm_s2: float = 3000.0,
    robust: str = "huber",
    robust_k: float = 1.345,
    covariance: bool = True,
) -> SmoothResult:
    """Smooth one fish's triangulated points.

    Parameters
    ----------
    points : ndarray, shape (n_frames, 3)
        Triangulated positions for consecutive frames, mm; NaN rows are gaps that the
        motion prior bridges. At least one row must be finite.
    fps : float
        Frame rate, 1/s.
    covariances : ndarray, shape (n_frames, 3, 3), optional
        Covariance of each triangulated point, mm^2 (from the triangulation); rows that are
        not finite fall back to ``measurement_sigma_mm``.
    measurement_sigma_mm : float
        Standard deviation of a triangulated point when no covariance is given, mm.
    accel_sigma_mm_s2 : float
        Standard deviation of the white-noise acceleration, mm/s^2 (spectral density
        ``q = sigma^2 dt``).
    robust : {"huber", "cauchy", "none"}
        Robust kernel of the measurement factors; ``robust_k`` its width in sigmas.
    covariance : bool
        Compute marginal covariances (costs about as much as the optimisation).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    ok = np.isfinite(pts).all(axis=1)
    if not ok.any():
        raise ValueError("smooth_track needs at least one finite point")
    dt = 1.0 / fps
    q = accel_sigma_mm_s2**2 * dt

    # Noise models.
    meas_noise = _measurement_noise(covariances, measurement_sigma_mm, robust, robust_k)

    # Graph.
    graph = gtsam.NonlinearFactorGraph()
    for k in np.flatnonzero(ok):
        graph.add(gtsam.PriorFactorPoint3(X(int(k)), pts[k], meas_noise(int(k))))
    q_psd = np.full((3, 1), q)
    for k in range(n - 1):
        graph.add(
            gtsam.WnoaMotionFactorPoint3(
                gtsam.StateData(X(k), V(k), k * dt),
                gtsam.StateData(X(k + 1), V(k + 1), (k + 1) * dt),
                q_psd,
            )
        )
    if ok.sum() == 1:
        # A lone measurement leaves the velocity free: pin it weakly at rest.
        graph.add(
            gtsam.PriorFactorPoint3(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e3))
        )

    # Initial values: linear interpolation over gaps.
    idx = np.arange(n)
    init_x = np.column_stack([np.interp(idx, idx[ok], pts[ok, d]) for d in range(3)])
    init_v = np.gradient(init_x, dt, axis=0) if n > 1 else np.zeros((1, 3))
    initial = gtsam.Values()
    for k in range(n):
        initial.insert(X(k), init_x[k])
        initial.insert(V(k), init_v[k])

    # Optimizer.
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    params.setRelativeErrorTol(1e-6)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    positions = np.array([result.atPoint3(X(k)) for k in range(n)])
    velocities = np.array([result.atPoint3(V(k)) for k in range(n)])
    cov = np.full((n, 3, 3), np.nan)
    if covariance:
        cov = _marginals(graph, result, [X(k) for k in range(n)])
    return SmoothResult(positions, velocities, cov)


def smooth_track_fixed_lag(
    points: np.ndarray,
    fps: float,
    lag_s: float,
    covariances: np.ndarray | None = None,
    measurement_sigma_mm: float = 1.0,
    accel_sigma_mm_s2: float = 3000.0,
    robust: str = "huber",
    robust_k: float = 1.345,
    covariance: bool = True,
) -> SmoothResult:
    """Smooth one fish's triangulated points online, with a fixed lag.

    The factors of :func:`smooth_track`, added frame by frame to a
    ``gtsam.BatchFixedLagSmoother``; frame ``k``'s position is read when frame
    ``k + lag`` arrives (the last ``lag`` frames at the end), so it depends on no
    measurement later than ``k + lag``.

    Parameters
    ----------
    points, fps, covariances, measurement_sigma_mm, accel_sigma_mm_s2, robust, robust_k
        As in :func:`smooth_track`.
    lag_s : float
        Smoother lag, s (> 0).
    covariance : bool
        Marginal covariance of each frame's position when it leaves the window (from the
        window's factors, so from no measurement later than ``k + lag``).
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    ok = np.isfinite(pts).all(axis=1)
    if not ok.any():
        raise ValueError("smooth_track_fixed_lag needs at least one finite point")
    if not lag_s > 0:
        raise ValueError(f"lag_s must be positive, got {lag_s}")
    dt = 1.0 / fps
    lag_frames = max(int(round(lag_s * fps)), 1)

    # Noise models.
    meas_noise = _measurement_noise(covariances, measurement_sigma_mm, robust, robust_k)
    q_psd = np.full((3, 1), accel_sigma_mm_s2**2 * dt)
    slow = gtsam.noiseModel.Isotropic.Sigma(3, 1e3)  # weak priors before the first point

    # half a frame of slack: frame k - lag is still in the window at frame k
    smoother = gtsam.BatchFixedLagSmoother((lag_frames + 0.5) * dt)
    positions = np.full((n, 3), np.nan)
    velocities = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    first = int(np.flatnonzero(ok)[0])
    guess_x, guess_v = pts[first].copy(), np.zeros(3)
    for k in range(n):
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        if ok[k]:
            graph.add(gtsam.PriorFactorPoint3(X(k), pts[k], meas_noise(k)))
        if k == 0:
            # the first state: weak priors, so the graph is determined before any motion
            graph.add(gtsam.PriorFactorPoint3(X(0), guess_x, slow))
            graph.add(gtsam.PriorFactorPoint3(V(0), np.zeros(3), slow))
        else:
            graph.add(
                gtsam.WnoaMotionFactorPoint3(
                    gtsam.StateData(X(k - 1), V(k - 1), (k - 1) * dt),
                    gtsam.StateData(X(k), V(k), k * dt),
                    q_psd,
                )
            )
            guess_x = guess_x + guess_v * dt
        values.insert(X(k), guess_x)
        values.insert(V(k), guess_v)
        stamps[X(k)] = stamps[V(k)] = k * dt
        smoother.update(graph, values, stamps)
        guess_x = smoother.calculateEstimatePoint3(X(k))
        guess_v = smoother.calculateEstimatePoint3(V(k))
        j = k - lag_frames
        if j >= 0:  # frame j leaves the window: its estimate is final
            positions[j] = smoother.calculateEstimatePoint3(X(j))
            velocities[j] = smoother.calculateEstimatePoint3(V(j))
            if covariance:
                cov[j] = _marginals(smoother.getFactors(), smoother.calculateEstimate(), [X(j)])[0]
    tail = list(range(max(n - lag_frames, 0), n))
    for j in tail:
        positions[j] = smoother.calculateEstimatePoint3(X(j))
        velocities[j] = smoother.calculateEstimatePoint3(V(j))
    if covariance and tail:
        cov[tail] = _marginals(
            smoother.getFactors(), smoother.calculateEstimate(), [X(j) for j in tail]
        )
    return SmoothResult(positions, velocities, cov)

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

RAY_PASSES = 10  # at most this many reweighting passes of the rays' factors ...
RAY_WEIGHT_TOL = 0.05  # ... until no weight changes by more than this share of itself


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


def _kernel(robust: str, robust_k: float):
    """The measurement factors' robust kernel (None: plain Gaussian)."""
    if robust == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(robust_k)
    if robust == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(robust_k)
    return None


def _robustly(robust: str, robust_k: float):
    """Noise model -> the same with the measurement factors' robust kernel."""
    kernel = _kernel(robust, robust_k)
    if kernel is None:
        return lambda base: base
    return lambda base: gtsam.noiseModel.Robust.Create(kernel, base)


def _measurement_noise(covariances, sigma_mm: float, robustly):
    """Frame index -> robust noise model of that frame's triangulated point."""
    isotropic = gtsam.noiseModel.Isotropic.Sigma(3, sigma_mm)

    def noise(k: int):
        base = isotropic
        if covariances is not None and np.isfinite(covariances[k]).all():
            base = gtsam.noiseModel.Gaussian.Covariance(covariances[k])
        return robustly(base)

    return noise


@dataclass
class RayObservation:
    """One view's detection that explains the positions of one or more tracks in a frame.

    With several members it is a blob of merged fish: its ray passes through the mean of
    their positions (a blob's centre lies between its fish), so the detection fixes
    where the group is and the motion decides how the fish are spread around it.

    Attributes
    ----------
    members : list of tuple of int
        ``(track, k)``: the track's index in the smoothed group and the frame's row.
    origin, direction : ndarray, shape (3,)
        The detection's back-projected ray (refracted into the water where it crosses an
        interface), mm; ``direction`` unit length.
    sigma_mm : float
        Standard deviation of the mean's distance from the ray, mm.
    """

    members: list
    origin: np.ndarray
    direction: np.ndarray
    sigma_mm: float


def _across(direction: np.ndarray) -> np.ndarray:
    """Two unit vectors across a ray, shape (2, 3)."""
    d = direction / np.linalg.norm(direction)
    return np.linalg.svd(np.eye(3) - np.outer(d, d))[0][:, :2].T


def _ray_offset(obs: RayObservation, positions) -> float:
    """Distance of the mean of ``positions`` (list of (3,), mm) from ``obs``'s ray, mm."""
    return float(np.linalg.norm(_across(obs.direction) @ (np.mean(positions, axis=0) - obs.origin)))


def _ray_factor(keys: list[int], obs: RayObservation, at: np.ndarray, sigma_mm: float):
    """Factor on the mean of ``keys``' positions: its offset across ``obs``'s ray (2D, mm).

    The offset is linear in the positions: a Gaussian factor with standard deviation
    ``sigma_mm``, held at the positions ``at`` (len(keys), 3) as its linearisation point.
    At most 3 keys (GTSAM's ``JacobianFactor``).
    """
    basis = _across(obs.direction)
    a = basis / len(keys)
    b = basis @ (np.asarray(obs.origin, float) - at.mean(axis=0))
    terms = [x for key in keys for x in (key, a)]
    noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma_mm)
    point = gtsam.Values()
    for key, x in zip(keys, at, strict=True):
        point.insert(key, x)
    return gtsam.LinearContainerFactor(gtsam.JacobianFactor(*terms, b, noise), point)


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
    """Smooth one fish's triangulated points (:func:`smooth_joint` for one track).

    Parameters
    ----------
    points : ndarray, shape (n_frames, 3)
        Triangulated positions for consecutive frames, mm; NaN rows are gaps that the
        motion prior bridges. At least one row must be finite.
    fps : float
        Frame rate, 1/s.
    covariances : ndarray, shape (n_frames, 3, 3), optional
        Covariance of each triangulated point, mm^2; rows that are not finite fall back to
        ``measurement_sigma_mm``.
    measurement_sigma_mm, accel_sigma_mm_s2, robust, robust_k, covariance
        As :func:`smooth_joint`.
    """
    return smooth_joint(
        [points],
        fps,
        None if covariances is None else [covariances],
        measurement_sigma_mm=measurement_sigma_mm,
        accel_sigma_mm_s2=accel_sigma_mm_s2,
        robust=robust,
        robust_k=robust_k,
        covariance=covariance,
    )[0]


def smooth_joint(
    points: list[np.ndarray],
    fps: float,
    covariances: list[np.ndarray] | None = None,
    rays: list[RayObservation] = (),
    measurement_sigma_mm: float = 1.0,
    accel_sigma_mm_s2: float = 3000.0,
    robust: str = "huber",
    robust_k: float = 1.345,
    covariance: bool = True,
) -> list[SmoothResult]:
    """Smooth several fish's tracks in one graph, tied by the detections they share.

    Each track has its own positions, velocities and motion factors; a
    :class:`RayObservation` with several members ties their positions in that frame.

    Parameters
    ----------
    points : list of ndarray, each shape (n_i, 3)
        Per track, triangulated positions for consecutive frames, mm; NaN rows are gaps
        that the motion prior bridges (or that ``rays`` constrain). Each track needs at
        least one finite row.
    fps : float
        Frame rate, 1/s.
    covariances : list of ndarray, each shape (n_i, 3, 3), optional
        Covariance of each triangulated point, mm^2 (from the triangulation); rows that are
        not finite fall back to ``measurement_sigma_mm``.
    rays : list of RayObservation
        Detections as rays, in addition to the points.
    measurement_sigma_mm : float
        Standard deviation of a triangulated point when no covariance is given, mm.
    accel_sigma_mm_s2 : float
        Standard deviation of the white-noise acceleration, mm/s^2 (spectral density
        ``q = sigma^2 dt``).
    robust : {"huber", "cauchy", "none"}
        Robust kernel of the measurement factors (points and rays); ``robust_k`` its width
        in sigmas.
    covariance : bool
        Compute marginal covariances (costs about as much as the optimisation).

    Returns
    -------
    list of SmoothResult
        One per track, in the order of ``points``.
    """
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in points]
    ok = [np.isfinite(p).all(axis=1) for p in pts]
    if not all(o.any() for o in ok):
        raise ValueError("smooth_track needs at least one finite point per track")
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in pts])])
    dt = 1.0 / fps
    q_psd = np.full((3, 1), accel_sigma_mm_s2**2 * dt)

    # Noise models.
    robustly = _robustly(robust, robust_k)

    # Graph.
    graph = gtsam.NonlinearFactorGraph()
    for i, p in enumerate(pts):
        meas_noise = _measurement_noise(
            None if covariances is None else covariances[i], measurement_sigma_mm, robustly
        )
        off = int(offsets[i])
        for k in np.flatnonzero(ok[i]):
            graph.add(gtsam.PriorFactorPoint3(X(off + int(k)), p[k], meas_noise(int(k))))
        for k in range(len(p) - 1):
            graph.add(
                gtsam.WnoaMotionFactorPoint3(
                    gtsam.StateData(X(off + k), V(off + k), k * dt),
                    gtsam.StateData(X(off + k + 1), V(off + k + 1), (k + 1) * dt),
                    q_psd,
                )
            )
        if ok[i].sum() == 1:
            # A lone measurement leaves the velocity free: pin it weakly at rest.
            graph.add(
                gtsam.PriorFactorPoint3(
                    V(off), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e3)
                )
            )

    # Initial values: linear interpolation over gaps.
    initial = gtsam.Values()
    init_x = []
    for i, p in enumerate(pts):
        idx = np.arange(len(p))
        init_x.append(np.column_stack([np.interp(idx, idx[ok[i]], p[ok[i], d]) for d in range(3)]))
        init_v = np.gradient(init_x[i], dt, axis=0) if len(p) > 1 else np.zeros((1, 3))
        for k in range(len(p)):
            initial.insert(X(int(offsets[i]) + k), init_x[i][k])
            initial.insert(V(int(offsets[i]) + k), init_v[k])

    # Optimizer. The rays' factors are linear, and GTSAM's linear factors take no robust
    # kernel: they are reweighted here instead (iteratively reweighted least squares), so
    # a detection that does not stand for the fish that took it pulls little.
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    params.setRelativeErrorTol(1e-6)
    kernel = _kernel(robust, robust_k)
    keys = [[X(int(offsets[i]) + int(k)) for i, k in obs.members] for obs in rays]
    weights = np.ones(len(rays))
    result = initial
    for _ in range(1 + (RAY_PASSES if rays and kernel is not None else 0)):
        full = gtsam.NonlinearFactorGraph(graph)
        for obs, ks, w in zip(rays, keys, weights, strict=True):
            at = np.array([result.atPoint3(key) for key in ks])
            full.add(_ray_factor(ks, obs, at, obs.sigma_mm / np.sqrt(w)))
        result = gtsam.LevenbergMarquardtOptimizer(full, result, params).optimize()
        if kernel is None or not rays:
            break
        offsets_mm = [
            _ray_offset(o, [result.atPoint3(key) for key in ks])
            for o, ks in zip(rays, keys, strict=True)
        ]
        new = np.array(
            [kernel.weight(e / o.sigma_mm) for e, o in zip(offsets_mm, rays, strict=True)]
        )
        if np.abs(new / weights - 1.0).max() < RAY_WEIGHT_TOL:
            break
        weights = new
    n_all = int(offsets[-1])
    cov = np.full((n_all, 3, 3), np.nan)
    if covariance:
        cov = _marginals(full, result, [X(k) for k in range(n_all)])
    out = []
    for i in range(len(pts)):
        ks = range(int(offsets[i]), int(offsets[i + 1]))
        out.append(
            SmoothResult(
                np.array([result.atPoint3(X(k)) for k in ks]),
                np.array([result.atPoint3(V(k)) for k in ks]),
                cov[offsets[i] : offsets[i + 1]],
            )
        )
    return out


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
    meas_noise = _measurement_noise(covariances, measurement_sigma_mm, _robustly(robust, robust_k))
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

"""Constant-velocity Kalman filters of 3D tracks, and the noise they fit to a recording.

:class:`CVKalman` runs link3d's per-frame filters (white-noise acceleration, the
smoother's motion model). :func:`fit_noise` fits that model's acceleration, and a factor
on the measurement covariances, to a recording's linked 3D measurements by maximum
likelihood, for the smoother (:mod:`zf3d.smooth`). Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

START_SPEED_MM_S = 200.0  # fit_noise: velocity std of a chunk's first state (a fast fish)


class CVKalman:
    """Constant-velocity Kalman filters of many 3D tracks (state: position mm, velocity mm/frame).

    White-noise acceleration of spectral density ``q`` (mm^2/frame^3), the same motion model
    as the smoother's.
    """

    def __init__(self, n: int, q: float) -> None:
        self.x = np.full((n, 6), np.nan)
        self.P = np.tile(np.eye(6) * 1e6, (n, 1, 1))
        I3, dt = np.eye(3), 1.0
        self.F = np.block([[I3, dt * I3], [np.zeros((3, 3)), I3]])
        self.Q = q * np.block([[dt**3 / 3 * I3, dt**2 / 2 * I3], [dt**2 / 2 * I3, dt * I3]])

    def predict(self, idx: np.ndarray) -> None:
        self.x[idx] = self.x[idx] @ self.F.T
        self.P[idx] = self.F @ self.P[idx] @ self.F.T + self.Q

    def innovation(self, k: int, z: np.ndarray, R: np.ndarray) -> float:
        """Squared Mahalanobis distance of measurement ``z`` (3,) with covariance ``R``."""
        y = z - self.x[k, :3]
        S = self.P[k, :3, :3] + R
        return float(y @ np.linalg.solve(S, y))

    def innovations(self, idx: np.ndarray, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Squared Mahalanobis distances (len(idx), len(z)) of measurements z (m, 3), R (m, 3, 3).

        NaN where a measurement is not finite.
        """
        y = z[None] - self.x[idx, None, :3]  # (a, m, 3)
        S = self.P[idx, None, :3, :3] + R[None]
        ok = np.isfinite(y).all(-1) & np.isfinite(S).all((-1, -2))
        out = np.full(ok.shape, np.nan)
        if ok.any():
            sol = np.linalg.solve(S[ok], y[ok][..., None])[..., 0]
            out[ok] = np.einsum("ni,ni->n", y[ok], sol)
        return out

    def update(self, k: int, z: np.ndarray, R: np.ndarray) -> None:
        S = self.P[k, :3, :3] + R
        K = np.linalg.solve(S, self.P[k, :3, :]).T  # (6, 3)
        self.x[k] = self.x[k] + K @ (z - self.x[k, :3])
        self.P[k] = self.P[k] - K @ self.P[k, :3, :]

    def start(self, k: int, z: np.ndarray, R: np.ndarray, vel_sigma: float) -> None:
        self.x[k] = np.r_[z, 0.0, 0.0, 0.0]
        self.P[k] = np.block([[R, np.zeros((3, 3))], [np.zeros((3, 3)), np.eye(3) * vel_sigma**2]])

    def start_many(self, idx: np.ndarray, z: np.ndarray, R: np.ndarray, vel_sigma: float) -> None:
        """:meth:`start` for the tracks ``idx`` at once: ``z`` (n, 3), ``R`` (n, 3, 3)."""
        self.x[idx, :3], self.x[idx, 3:] = z, 0.0
        self.P[idx] = 0.0
        self.P[idx, :3, :3] = R
        self.P[idx, 3:, 3:] = np.eye(3) * vel_sigma**2

    def update_many(
        self, idx: np.ndarray, z: np.ndarray, R: np.ndarray, huber_k: float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` for the tracks ``idx`` at once, robustly.

        An innovation beyond ``huber_k`` sigmas updates with Huber's weight. Returns the
        innovations' Mahalanobis distances (n,) and log-determinants of their covariances
        (n,), the terms of the likelihood.
        """
        y = z - self.x[idx, :3]
        S = self.P[idx, :3, :3] + R
        Si = np.linalg.inv(S)
        d = np.sqrt(np.maximum(np.einsum("bi,bij,bj->b", y, Si, y), 0.0))
        weight = np.where(d < huber_k, 1.0, huber_k / np.maximum(d, 1e-12))
        K = self.P[idx, :, :3] @ Si * weight[:, None, None]
        self.x[idx] += np.einsum("bij,bj->bi", K, y)
        self.P[idx] -= K @ self.P[idx, :3, :]
        return d, np.linalg.slogdet(S)[1]


@dataclass
class NoiseFit:
    """Smoother noise fitted to a recording's 3D measurements (:func:`fit_noise`).

    Attributes
    ----------
    accel_sigma_mm_s2 : float
        White-noise acceleration, mm/s^2.
    measurement_scale : float
        Factor (>= 1) on the measurement covariances.
    n_measurements : int
        Measurements the likelihood used.
    """

    accel_sigma_mm_s2: float
    measurement_scale: float
    n_measurements: int


def _cv_neg_loglik(
    z: np.ndarray, cov: np.ndarray, fps: float, accel: float, huber_k: float
) -> float:
    """Robust negative log-likelihood of measurement chunks under :class:`CVKalman`.

    ``z`` (B, L, 3) mm, NaN where a chunk has no measurement; ``cov`` (B, L, 3, 3) mm^2;
    ``accel`` mm/s^2. The filters' innovations (prediction error decomposition); an
    innovation beyond ``huber_k`` sigmas counts linearly and updates with Huber's weight,
    so wrong associations do not set the noise.
    """
    B, L = z.shape[:2]
    kf = CVKalman(B, (accel / fps**2) ** 2)  # per frame, as link3d's
    ok = np.isfinite(z).all(axis=-1) & np.isfinite(cov).all(axis=(-1, -2))
    started = np.zeros(B, bool)
    total = 0.0
    for k in range(L):
        run = np.flatnonzero(started)
        if run.size:
            kf.predict(run)
        first = np.flatnonzero(ok[:, k] & ~started)  # a chunk starts at its first point
        kf.start_many(first, z[first, k], cov[first, k], START_SPEED_MM_S / fps)
        started[first] = True
        u = run[ok[run, k]]
        if u.size:
            d, logdet = kf.update_many(u, z[u, k], cov[u, k], huber_k)
            rho = np.where(d < huber_k, d**2, 2 * huber_k * d - huber_k**2)
            total += 0.5 * float((logdet + rho).sum())
    return total


def fit_noise(
    points: list[np.ndarray],
    covariances: list[np.ndarray],
    fps: float,
    accel0_mm_s2: float = 3000.0,
    chunk: int = 300,
    huber_k: float = 5.0,
    max_chunks: int = 1000,
    min_measurements: int = 30,
) -> NoiseFit:
    """Fit the white-noise acceleration and a measurement-covariance scale to 3D tracks.

    Maximum likelihood of the tracks' constant-velocity Kalman innovations over
    ``(log accel, log scale)`` (Nelder-Mead), the scale bounded below by 1. Below 1 the
    fit would say the measurements are better than their covariances: on 2D-tracker
    output the errors are mostly slow (a body-centre offset that lasts), which no
    smoothing removes and a white-noise fit does not see, so the stated covariances stay.
    Tracks are cut into chunks of at most ``chunk`` frames that the filter runs side by
    side; of more than ``max_chunks`` chunks an evenly spaced subset is used (two
    parameters need no more, and memory stays bounded on hour-long recordings).

    Parameters
    ----------
    points : list of ndarray, each (n_frames_i, 3)
        One fish's consecutive frames per entry, mm; NaN rows are gaps.
    covariances : list of ndarray, each (n_frames_i, 3, 3)
        Their measurement covariances, mm^2.
    fps : float
        Frame rate, 1/s.
    accel0_mm_s2 : float
        Starting value, mm/s^2.
    chunk : int
    huber_k : float
        Innovations beyond this many sigmas count linearly.
    max_chunks : int
    min_measurements : int
        Fewer usable measurements raise ``ValueError``.

    Returns
    -------
    NoiseFit
    """
    from scipy.optimize import minimize

    zs, cs = [], []
    for z, c in zip(points, covariances, strict=True):
        for a in range(0, len(z), chunk):
            if np.isfinite(z[a : a + chunk]).all(axis=1).sum() >= 3:
                zs.append(z[a : a + chunk])
                cs.append(c[a : a + chunk])
    n_used = sum(int(np.isfinite(z).all(axis=1).sum()) for z in zs)
    if n_used < min_measurements:
        raise ValueError(
            f"{n_used} 3D measurements in stretches of 3 or more are too few to fit the "
            f"noise ({min_measurements} needed)"
        )
    if len(zs) > max_chunks:
        keep = np.linspace(0, len(zs) - 1, max_chunks).round().astype(int)
        zs, cs = [zs[i] for i in keep], [cs[i] for i in keep]
    L = max(len(z) for z in zs)
    Z = np.full((len(zs), L, 3), np.nan)
    C = np.full((len(zs), L, 3, 3), np.nan)
    for b, (z, c) in enumerate(zip(zs, cs, strict=True)):
        Z[b, : len(z)], C[b, : len(z)] = z, c
    lo, hi = np.log([1.0, 1e5])  # mm/s^2: a resting fish to a startle

    def unpack(th):
        return float(np.exp(np.clip(th[0], lo, hi))), float(np.exp(max(th[1], 0.0)))

    def cost(th):
        accel, scale = unpack(th)
        return _cv_neg_loglik(Z, scale * C, fps, accel, huber_k)

    x0 = np.array([np.log(accel0_mm_s2), 0.5])
    simplex = np.vstack([x0, x0 + np.eye(2)])
    opt = {"initial_simplex": simplex, "xatol": 0.02, "fatol": 0.1, "maxiter": 200}
    accel, scale = unpack(minimize(cost, x0, method="Nelder-Mead", options=opt).x)
    return NoiseFit(accel, scale, int(np.isfinite(Z).all(axis=-1).sum()))

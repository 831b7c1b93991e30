"""Refraction at flat interfaces (water surface, aquarium glass), pure numpy.

A camera in air looks into water through one flat interface: the water surface, or a glass
wall of the tank (optionally of finite thickness). Light bends by Snell's law at each face,
so a camera behind an interface is not a pinhole camera any more:

- :func:`project_refracted` maps a point in water to a pixel by solving for the point
  where its light ray crosses the interface (a 1-D root find in the plane of incidence,
  safeguarded Newton, vectorised, converged to 1e-9 mm), then projecting that point with
  the camera's pinhole model (with distortion);
- :func:`backproject_refracted` maps a pixel to its ray in water: origin on the (inner
  face of the) interface, direction after refraction.

Geometry (world frame, mm): the interface is the plane through ``point`` with unit
``normal``; the normal is oriented towards the camera (outer, air side) automatically.
With ``glass_mm > 0`` the plane is the outer face of a glass slab (index ``n_glass``)
whose inner face lies ``glass_mm`` further from the camera.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zf3d.errors import Zf3dError

N_AIR = 1.0
N_WATER = 1.333
N_GLASS = 1.49
_TOL_MM = 1e-9
_MAX_ITER = 100


@dataclass
class Interface:
    """A flat refracting interface between the camera's medium and the water.

    Parameters
    ----------
    point : ndarray, shape (3,)
        A point of the (outer face of the) interface plane, world frame, mm.
    normal : ndarray, shape (3,)
        Plane normal (any length, either sign: it is oriented towards the camera when used).
    n_outer : float
        Refractive index on the camera's side (air: 1.0).
    n_inner : float
        Refractive index on the far side (water: 1.333).
    glass_mm : float
        Thickness of a glass slab behind the outer face, mm (0: a bare surface).
    n_glass : float
        Refractive index of the glass (1.49, acrylic).
    """

    point: np.ndarray
    normal: np.ndarray
    n_outer: float = N_AIR
    n_inner: float = N_WATER
    glass_mm: float = 0.0
    n_glass: float = N_GLASS

    def __post_init__(self) -> None:
        self.point = np.asarray(self.point, dtype=np.float64).ravel()
        self.normal = np.asarray(self.normal, dtype=np.float64).ravel()
        if self.point.shape != (3,) or self.normal.shape != (3,):
            raise Zf3dError(
                f"interface: point and normal need 3 values each, got {self.point.tolist()} "
                f"and {self.normal.tolist()}"
            )
        nn = float(np.linalg.norm(self.normal))
        if not np.isfinite(nn) or nn < 1e-12:
            raise Zf3dError(f"interface: normal {self.normal.tolist()} is not a direction")
        self.normal = self.normal / nn
        self.n_outer, self.n_inner = float(self.n_outer), float(self.n_inner)
        self.glass_mm, self.n_glass = float(self.glass_mm), float(self.n_glass)
        if self.glass_mm < 0:
            raise Zf3dError(f"interface: glass_mm {self.glass_mm} must be >= 0")
        if min(self.n_outer, self.n_inner, self.n_glass) <= 0:
            raise Zf3dError("interface: refractive indices must be positive")
        if self.n_inner < self.n_outer or (self.glass_mm > 0 and self.n_glass < self.n_outer):
            raise Zf3dError(
                f"interface: n_outer {self.n_outer} exceeds n_inner {self.n_inner} or n_glass "
                f"{self.n_glass}; the camera must be on the optically thinner side"
            )

    def oriented_normal(self, center: np.ndarray) -> np.ndarray:
        """Unit normal pointing from the plane towards ``center`` (3,), the camera centre."""
        side = float((np.asarray(center, float) - self.point) @ self.normal)
        if abs(side) < 1e-9:
            raise Zf3dError(
                f"interface: the camera centre {np.round(center, 3).tolist()} lies on the "
                f"interface plane through {self.point.tolist()}; check point and normal"
            )
        return self.normal if side > 0 else -self.normal

    def to_dict(self) -> dict:
        """Plain-Python description for YAML / JSON."""
        d = {
            "point": (np.round(self.point, 9) + 0.0).tolist(),
            "normal": (np.round(self.normal, 12) + 0.0).tolist(),
            "n_outer": self.n_outer,
            "n_inner": self.n_inner,
        }
        if self.glass_mm > 0:
            d["glass_mm"] = self.glass_mm
            d["n_glass"] = self.n_glass
        return d

    @classmethod
    def from_dict(cls, d: dict, where: str = "interface") -> Interface:
        """Inverse of :meth:`to_dict` (also reads experiment.yaml ``interfaces`` entries)."""
        if not isinstance(d, dict) or "point" not in d or "normal" not in d:
            raise Zf3dError(f"{where}: needs 'point' and 'normal' (3 values each, mm)")
        try:
            return cls(
                point=d["point"],
                normal=d["normal"],
                n_outer=d.get("n_outer", N_AIR),
                n_inner=d.get("n_inner", N_WATER),
                glass_mm=d.get("glass_mm", 0.0),
                n_glass=d.get("n_glass", N_GLASS),
            )
        except (TypeError, ValueError) as exc:
            raise Zf3dError(f"{where}: invalid interface ({exc})") from exc
        except Zf3dError as exc:
            # the checks in __post_init__ say "interface: ...": name where it was read instead
            raise Zf3dError(f"{where}: {str(exc).removeprefix('interface: ')}") from exc


def refract(d: np.ndarray, normal: np.ndarray, n1: float, n2: float) -> np.ndarray:
    """Refract unit directions at a surface (Snell's law, vector form).

    Parameters
    ----------
    d : ndarray, shape (..., 3)
        Unit directions of the incident rays.
    normal : ndarray, shape (..., 3) or (3,)
        Unit surface normal (either sign; it is flipped to face the incident ray).
    n1, n2 : float
        Refractive indices of the medium the ray comes from and goes into.

    Returns
    -------
    ndarray, shape (..., 3)
        Unit refracted directions; NaN on total internal reflection.
    """
    d = np.asarray(d, dtype=np.float64)
    n = np.broadcast_to(np.asarray(normal, dtype=np.float64), d.shape)
    cos_i = -np.einsum("...i,...i->...", d, n)
    n = np.where((cos_i < 0)[..., None], -n, n)
    cos_i = np.abs(cos_i)
    eta = n1 / n2
    k = 1.0 - eta**2 * (1.0 - cos_i**2)
    with np.errstate(invalid="ignore"):
        t = eta * d + (eta * cos_i - np.sqrt(k))[..., None] * n
    t[k < 0] = np.nan
    return t


def refraction_points(center: np.ndarray, points: np.ndarray, iface: Interface) -> np.ndarray:
    """Where the light from each point in water crosses the interface's outer face.

    The path camera centre -> outer face (air) -> inner face (glass) -> point (water) obeys
    Snell's law at each face. In the plane of incidence the unknown is the horizontal
    distance ``s`` (along the plane) from the foot of the camera centre to the crossing:
    ``f(s) = s + g tan(theta_g) + w tan(theta_w) - r = 0`` with ``n_outer sin(theta_a) =
    n_glass sin(theta_g) = n_inner sin(theta_w)``. ``f`` increases on ``[0, r]`` with
    ``f(0) <= 0 <= f(r)``; it is solved by Newton's method safeguarded by bisection, all
    points at once, to ``|f| < 1e-9`` mm.

    Parameters
    ----------
    center : ndarray, shape (3,)
        Camera centre, world frame, mm (on the outer side).
    points : ndarray, shape (n, 3)
        Points, mm. Points on the camera's side of the outer face are their own crossing
        (seen directly); points inside the glass use the glass part only.

    Returns
    -------
    ndarray, shape (n, 3)
        Crossing points on the outer face, mm (NaN for NaN input).
    """
    c = np.asarray(center, dtype=np.float64)
    x = np.asarray(points, dtype=np.float64)
    nrm = iface.oriented_normal(c)
    hc = float((c - iface.point) @ nrm)  # camera height above the outer face, > 0
    hx = (iface.point - x) @ nrm  # depth of each point below the outer face
    foot = c - hc * nrm
    rel = x - foot
    horiz = rel - np.outer(rel @ nrm, nrm)
    r = np.linalg.norm(horiz, axis=1)
    e = np.divide(horiz, r[:, None], out=np.zeros_like(horiz), where=r[:, None] > 0)
    below = hx > 0
    tg = np.clip(hx, 0.0, iface.glass_mm)  # glass path thickness
    hw = np.maximum(hx - iface.glass_mm, 0.0)  # water path depth
    n1, ng, n2 = iface.n_outer, iface.n_glass, iface.n_inner

    def f_and_df(s, i):
        tg_i, hw_i = tg[i], hw[i]
        q = np.sqrt(s**2 + hc**2)
        p = n1 * s / q  # ray parameter n sin(theta), invariant along the path
        dp = n1 * hc**2 / q**3
        ag = np.maximum(ng**2 - p**2, 1e-300)
        aw = np.maximum(n2**2 - p**2, 1e-300)
        f = s + tg_i * p / np.sqrt(ag) + hw_i * p / np.sqrt(aw) - r[i]
        df = 1.0 + (tg_i * ng**2 / ag**1.5 + hw_i * n2**2 / aw**1.5) * dp
        return f, df

    lo = np.zeros_like(r)
    hi = r.copy()
    s = r * hc / (hc + np.maximum(hx, 0.0) * n1 / n2 + 1e-300)  # paraxial first guess
    active = below & np.isfinite(r) & (r > 0)
    for _ in range(_MAX_ITER):
        if not active.any():
            break
        idx = np.flatnonzero(active)
        f, df = f_and_df(s[idx], idx)
        done = np.abs(f) < _TOL_MM
        neg = f < 0
        lo_a, hi_a = lo[active], hi[active]
        lo_a = np.where(neg, s[active], lo_a)
        hi_a = np.where(neg, hi_a, s[active])
        step = s[active] - f / df
        bad = ~np.isfinite(step) | (step <= lo_a) | (step >= hi_a)
        new = np.where(bad, 0.5 * (lo_a + hi_a), step)
        new = np.where(done, s[active], new)
        s[idx], lo[idx], hi[idx] = new, lo_a, hi_a
        active[idx[done | (hi_a - lo_a < 1e-12)]] = False
    out = foot + s[:, None] * e
    out[~below] = x[~below]  # on the camera's side: no refraction
    out[~np.isfinite(x).all(axis=1)] = np.nan
    return out


def project_refracted(camera, points: np.ndarray) -> np.ndarray:
    """Project points in water to pixels through the camera's interface.

    Parameters
    ----------
    camera : zf3d.camera.Camera
        A camera with ``interface`` set.
    points : ndarray, shape (n, 3)
        World points, mm (in water; points on the camera's side are projected directly).

    Returns
    -------
    ndarray, shape (n, 2)
        Distorted pixels, px; NaN for NaN points or crossings behind the camera.
    """
    pts = np.asarray(points, dtype=np.float64)
    q = refraction_points(camera.center, pts, camera.interface)
    return camera.project_pinhole(q)


def backproject_refracted(camera, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project pixels to rays in water through the camera's interface.

    Parameters
    ----------
    camera : zf3d.camera.Camera
        A camera with ``interface`` set.
    pixels : ndarray, shape (n, 2)
        Distorted pixels, px.

    Returns
    -------
    origins : ndarray, shape (n, 3)
        Where each ray enters the water (the inner face of the interface), mm.
    directions : ndarray, shape (n, 3)
        Unit directions in water, world frame. NaN for pixels whose ray misses the
        interface (points away from it).
    """
    iface = camera.interface
    o, d = camera.rays_pinhole(pixels)
    nrm = iface.oriented_normal(camera.center)
    hc = float((camera.center - iface.point) @ nrm)
    cos = -(d @ nrm)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(cos > 1e-12, hc / cos, np.nan)
    q = o + lam[:, None] * d
    if iface.glass_mm > 0:
        dg = refract(d, nrm, iface.n_outer, iface.n_glass)
        q = q + (iface.glass_mm / -(dg @ nrm))[:, None] * dg
        dw = refract(dg, nrm, iface.n_glass, iface.n_inner)
    else:
        dw = refract(d, nrm, iface.n_outer, iface.n_inner)
    bad = ~np.isfinite(q).all(axis=1) | ~np.isfinite(dw).all(axis=1)
    q[bad] = np.nan
    dw[bad] = np.nan
    return q, dw / np.linalg.norm(dw, axis=1, keepdims=True)

"""Pinhole cameras with OpenCV distortion, and groups of them.

Conventions (shared by every stage):

- World points are in mm; a camera maps a world point ``X`` to camera coordinates
  ``R @ X + t`` (OpenCV axes: x right, y down, z forward).
- Pixels are distorted image coordinates in px, origin at the centre of the top-left pixel.
- Missing values are NaN, never dropped rows, so array shapes stay fixed.
- A camera may look into the water through a flat :class:`~zf3d.refraction.Interface`
  (``Camera.interface``); :meth:`Camera.project` and :meth:`Camera.rays` then follow the
  refracted light path, and ray origins lie on the interface instead of the optical centre.
  Everything built on rays (:meth:`CameraGroup.rays`, :func:`triangulate_rays`,
  :func:`ray_distance`) is refraction-aware; :meth:`CameraGroup.triangulate` (DLT) is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from zf3d.errors import Zf3dError
from zf3d.refraction import Interface, backproject_refracted, project_refracted


def _as_points(points: np.ndarray, dim: int, what: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.ndim != 2 or pts.shape[1] != dim:
        raise Zf3dError(f"{what}: expected an array of shape (n, {dim}), got {pts.shape}")
    return pts


@dataclass
class Camera:
    """One calibrated camera.

    Parameters
    ----------
    name : str
        View name (``top``, ``front``, ...).
    K : ndarray, shape (3, 3)
        Intrinsic matrix, px.
    dist : ndarray, shape (k,)
        OpenCV distortion coefficients (k in 4, 5, 8, 12, 14).
    R : ndarray, shape (3, 3)
        World-to-camera rotation.
    t : ndarray, shape (3,)
        World-to-camera translation, mm.
    image_size : tuple of int
        ``(width, height)`` in px.
    interface : Interface, optional
        Flat refracting interface (world frame) between the camera and the water; None for
        a plain pinhole camera.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    image_size: tuple[int, int] = (0, 0)
    interface: Interface | None = None

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).ravel()
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).ravel()
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        if isinstance(self.interface, dict):
            self.interface = Interface.from_dict(self.interface, f"camera {self.name}: interface")

    # -- geometry -------------------------------------------------------------------------
    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates, shape (3,), mm."""
        return -self.R.T @ self.t

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues vector of :attr:`R`, shape (3,)."""
        return cv2.Rodrigues(self.R)[0].ravel()

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) mm to camera coordinates (n, 3) mm."""
        pts = _as_points(points, 3, f"camera {self.name}: points")
        return pts @ self.R.T + self.t

    def pinhole(self) -> Camera:
        """This camera without its interface (a copy; arrays are shared)."""
        return replace(self, interface=None)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Project world points to distorted pixels (through the interface when set).

        Parameters
        ----------
        points : ndarray, shape (n, 3)
            World points, mm (in water when an interface is set). NaN rows give NaN pixels.

        Returns
        -------
        ndarray, shape (n, 2)
            Pixels, px. Points behind the camera give NaN.
        """
        if self.interface is not None:
            pts = _as_points(points, 3, f"camera {self.name}: points")
            return project_refracted(self, pts)
        return self.project_pinhole(points)

    def project_pinhole(self, points: np.ndarray) -> np.ndarray:
        """Project world points (n, 3) mm to pixels (n, 2) px ignoring any interface."""
        pts = _as_points(points, 3, f"camera {self.name}: points")
        out = np.full((len(pts), 2), np.nan)
        cam = self.to_camera(pts)
        ok = np.isfinite(cam).all(axis=1) & (cam[:, 2] > 1e-9)
        if ok.any():
            px, _ = cv2.projectPoints(pts[ok], self.rvec, self.t, self.K, self.dist)
            out[ok] = px.reshape(-1, 2)
        return out

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Distorted pixels (n, 2) px to normalised image coordinates (n, 2) (z = 1)."""
        px = _as_points(pixels, 2, f"camera {self.name}: pixels")
        out = np.full_like(px, np.nan)
        ok = np.isfinite(px).all(axis=1)
        if ok.any():
            # Iterative undistortion; more iterations than the default for strong lenses.
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            src = px[ok].reshape(-1, 1, 2)
            if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
                und = cv2.undistortPointsIter(src, self.K, self.dist, None, None, crit)
            else:  # OpenCV 5 folded the criteria into undistortPoints
                und = cv2.undistortPoints(src, self.K, self.dist, None, None, criteria=crit)
            out[ok] = und.reshape(-1, 2)
        return out

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels to world rays (in water when an interface is set).

        Parameters
        ----------
        pixels : ndarray, shape (n, 2)
            Distorted pixels, px.

        Returns
        -------
        origins : ndarray, shape (n, 3)
            Ray origins, mm: the optical centre, or with an interface the point where the
            ray enters the water (NaN when the ray misses the interface).
        directions : ndarray, shape (n, 3)
            Unit ray directions in the world frame (after refraction).
        """
        if self.interface is not None:
            return backproject_refracted(self, pixels)
        return self.rays_pinhole(pixels)

    def rays_pinhole(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole rays of pixels (n, 2) px, ignoring any interface: origins at the optical
        centre (n, 3) mm, unit directions (n, 3)."""
        norm = self.undistort(pixels)
        d_cam = np.column_stack([norm, np.ones(len(norm))])
        d = d_cam @ self.R  # R.T @ d for each row
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        origins = np.broadcast_to(self.center, d.shape).copy()
        return origins, d

    # -- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Plain-Python description (lists, floats) for YAML / JSON."""
        d = {
            "image_size": [int(v) for v in self.image_size],
            "K": np.round(self.K, 9).tolist(),
            "dist": np.round(self.dist, 12).tolist(),
            "R": np.round(self.R, 12).tolist(),
            "t": np.round(self.t, 9).tolist(),
        }
        if self.interface is not None:
            d["interface"] = self.interface.to_dict()
        return d

    @classmethod
    def from_dict(cls, name: str, d: dict) -> Camera:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(
                name=name,
                K=d["K"],
                dist=d.get("dist", np.zeros(5)),
                R=d.get("R", np.eye(3)),
                t=d.get("t", np.zeros(3)),
                image_size=tuple(d.get("image_size", (0, 0))),
                interface=d.get("interface"),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise Zf3dError(f"camera {name}: invalid description ({exc})") from exc


def closest_point_to_rays(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares point closest to a set of rays.

    Parameters
    ----------
    origins, directions : ndarray, shape (n_rays, n_points, 3)
        Ray origins (mm) and unit directions. NaN rays are ignored.

    Returns
    -------
    ndarray, shape (n_points, 3)
        The point minimising the summed squared distance to its rays, mm; NaN where
        fewer than two rays are valid.
    """
    return triangulate_rays(origins, directions)[0]


def triangulate_rays(
    origins: np.ndarray, directions: np.ndarray, sigma: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares point closest to rays, with its covariance.

    Parameters
    ----------
    origins, directions : ndarray, shape (n_rays, n_points, 3)
        Ray origins (mm) and unit directions. NaN rays are ignored.
    sigma : ndarray, shape (n_rays, n_points), optional
        Standard deviation of the point's distance from each ray, mm (isotropic across the
        ray). Default 1 for every ray.

    Returns
    -------
    points : ndarray, shape (n_points, 3)
        mm; NaN where fewer than two rays are valid.
    cov : ndarray, shape (n_points, 3, 3)
        Covariance of each point, mm^2 (``(sum_i (I - d_i d_i^T) / sigma_i^2)^-1``).
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    valid = np.isfinite(o).all(-1) & np.isfinite(d).all(-1)
    w = np.ones(valid.shape) if sigma is None else 1.0 / np.asarray(sigma, float) ** 2
    valid &= np.isfinite(w)
    w = np.where(valid, w, 0.0)
    o = np.where(valid[..., None], o, 0.0)
    d = np.where(valid[..., None], d, 0.0)
    # Sum over rays of w (I - d d^T); A x = sum w (I - d d^T) o.
    proj = np.eye(3)[None, None] - d[..., :, None] * d[..., None, :]
    proj = proj * w[..., None, None]
    A = proj.sum(axis=0)
    b = np.einsum("rnij,rnj->ni", proj, o)
    n = o.shape[1]
    out = np.full((n, 3), np.nan)
    cov = np.full((n, 3, 3), np.nan)
    ok = valid.sum(axis=0) >= 2
    ok[ok] = np.abs(np.linalg.det(A[ok])) > 1e-12 * np.maximum(w.sum(axis=0)[ok], 1e-300) ** 3
    if ok.any():
        out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
        cov[ok] = np.linalg.inv(A[ok])
    return out, cov


def ray_distance(o1, d1, o2, d2) -> np.ndarray:
    """Shortest distance between pairs of rays (broadcasting), mm.

    Parameters
    ----------
    o1, d1, o2, d2 : ndarray, shape (..., 3)
        Origins and unit directions.

    Returns
    -------
    ndarray, shape (...)
        Distance between the two lines; for near-parallel rays, the distance of
        ``o2`` to the first line.
    """
    n = np.cross(d1, d2)
    nn = np.linalg.norm(n, axis=-1)
    w = o2 - o1
    skew = np.abs(np.einsum("...i,...i->...", w, n)) / np.maximum(nn, 1e-12)
    par = np.linalg.norm(np.cross(w, d1), axis=-1)
    return np.where(nn > 1e-9, skew, par)


@dataclass
class CameraGroup:
    """Several cameras in one world frame.

    Parameters
    ----------
    cameras : list of Camera
        In view order; the first camera defines the default world frame.
    world : str
        Description of the world frame (for file headers), e.g. ``"camera:top"``.
    """

    cameras: list[Camera]
    world: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.cameras:
            raise Zf3dError("a camera group needs at least one camera")
        if not self.world:
            self.world = f"camera:{self.cameras[0].name}"

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return len(self.cameras)

    def __getitem__(self, key: int | str) -> Camera:
        if isinstance(key, str):
            for cam in self.cameras:
                if cam.name == key:
                    return cam
            raise Zf3dError(f"no camera named {key!r} in calibration (have {self.names})")
        return self.cameras[key]

    def subset(self, names: list[str]) -> CameraGroup:
        """The group restricted to ``names``, in that order."""
        return CameraGroup([self[n] for n in names], world=self.world, metadata=self.metadata)

    def pinhole(self) -> CameraGroup:
        """The group with every camera's interface removed."""
        return CameraGroup([c.pinhole() for c in self.cameras], self.world, self.metadata)

    def with_interfaces(self, interfaces: dict, where: str = "interfaces") -> CameraGroup:
        """A copy whose cameras get the interfaces of ``interfaces``.

        Parameters
        ----------
        interfaces : dict
            ``{view: Interface or dict}`` (the ``interfaces`` entry of ``experiment.yaml``:
            ``point``, ``normal`` (world frame, mm), ``n_outer``, ``n_inner``, ``glass_mm``,
            ``n_glass``); views not listed keep their own.
        where : str
            Name of the source, for error messages (e.g. the experiment.yaml path).
        """
        unknown = sorted(set(interfaces) - set(self.names))
        if unknown:
            raise Zf3dError(
                f"{where}: interfaces for unknown view(s) {unknown}; the views are {self.names}"
            )
        cams = []
        for c in self.cameras:
            spec = interfaces.get(c.name)
            if spec is None:
                cams.append(replace(c))
                continue
            if not isinstance(spec, Interface):
                spec = Interface.from_dict(spec, f"{where}: {c.name}")
            cams.append(replace(c, interface=spec))
        return CameraGroup(cams, self.world, self.metadata)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) mm to pixels (n_cams, n, 2) px."""
        return np.stack([c.project(points) for c in self.cameras])

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (n_cams, n, 2) to ray origins and directions, each (n_cams, n, 3)."""
        pixels = np.asarray(pixels, dtype=np.float64)
        if pixels.ndim != 3 or pixels.shape[0] != len(self) or pixels.shape[2] != 2:
            raise Zf3dError(f"expected pixels of shape ({len(self)}, n, 2), got {pixels.shape}")
        res = [c.rays(p) for c, p in zip(self.cameras, pixels, strict=True)]
        return np.stack([r[0] for r in res]), np.stack([r[1] for r in res])

    def triangulate(self, pixels: np.ndarray) -> np.ndarray:
        """Linear (DLT) triangulation in normalised coordinates (pinhole model).

        Interfaces are ignored: for refracting cameras use :meth:`rays` and
        :func:`triangulate_rays`.

        Parameters
        ----------
        pixels : ndarray, shape (n_cams, n, 2)
            Distorted pixels, NaN where a camera does not see the point.

        Returns
        -------
        ndarray, shape (n, 3)
            World points, mm; NaN where fewer than two cameras see the point.
        """
        pixels = np.asarray(pixels, dtype=np.float64)
        n = pixels.shape[1]
        norm = np.stack([c.undistort(p) for c, p in zip(self.cameras, pixels, strict=True)])
        P = np.stack([np.hstack([c.R, c.t[:, None]]) for c in self.cameras])  # (c, 3, 4)
        valid = np.isfinite(norm).all(-1)  # (c, n)
        # Two DLT rows per camera: u*P3 - P1, v*P3 - P2, zeroed where missing.
        u = np.nan_to_num(norm[..., 0])[..., None]
        v = np.nan_to_num(norm[..., 1])[..., None]
        r1 = u * P[:, None, 2, :] - P[:, None, 0, :]
        r2 = v * P[:, None, 2, :] - P[:, None, 1, :]
        A = np.concatenate([r1, r2], axis=0) * np.concatenate([valid, valid])[..., None]
        A = np.transpose(A, (1, 0, 2))  # (n, 2c, 4)
        out = np.full((n, 3), np.nan)
        ok = valid.sum(axis=0) >= 2
        if ok.any():
            _, _, vt = np.linalg.svd(A[ok])
            X = vt[:, -1, :]
            out[ok] = X[:, :3] / X[:, 3:4]
        return out

    def reprojection_error(self, points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """Distance between projected ``points`` (n, 3) and ``pixels`` (n_cams, n, 2), px.

        Returns an array (n_cams, n), NaN where either is missing.
        """
        proj = self.project(points)
        return np.linalg.norm(proj - np.asarray(pixels, dtype=np.float64), axis=-1)

    def to_dict(self) -> dict:
        return {
            "world": self.world,
            "cameras": {c.name: c.to_dict() for c in self.cameras},
            **({"metadata": self.metadata} if self.metadata else {}),
        }

    @classmethod
    def from_dict(cls, d: dict) -> CameraGroup:
        cams = d.get("cameras")
        if not isinstance(cams, dict) or not cams:
            raise Zf3dError("calibration: 'cameras' must be a non-empty mapping of view -> camera")
        extra = {k: v for k, v in cams.items()}
        group = [Camera.from_dict(name, c) for name, c in extra.items()]
        return cls(group, world=d.get("world", ""), metadata=d.get("metadata", {}) or {})

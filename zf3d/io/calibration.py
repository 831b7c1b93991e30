"""``calibration.yaml``: the project's calibration file (versioned).

Layout (version 1)::

    version: 1
    world: camera:top        # or "tank" when experiment.yaml defines a world reference
    units: {length: mm, pixels: px}
    cameras:
      top:   {image_size: [w, h], K: 3x3, dist: [k1, k2, p1, p2, k3, ...], R: 3x3, t: [3],
              rms_px: 0.21, n_images: 18}
      front: {...,             # optional flat refracting interface (world frame, mm):
              interface: {point: [0, 290, 0], normal: [0, 1, 0], n_outer: 1.0, n_inner: 1.333,
                          glass_mm: 0, n_glass: 1.49}}   # glass_mm, n_glass only when > 0
    stereo: {rms_px: 0.3, pairs: {...}}
    metadata: {...}

``R`` and ``t`` map world points (mm) into the camera frame: ``x_cam = R @ X + t``.
A camera with an ``interface`` projects and back-projects through it
(:mod:`zf3d.refraction`); files without one read as before (still version 1).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml

from zf3d.camera import CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.experiment import load_yaml, short
from zf3d.io.tables import atomic_path

VERSION = 1
DIST_LENGTHS = (0, 4, 5, 8, 12, 14)  # the distortion models OpenCV takes (0: none)
# Tolerates a rotation typed with a few decimals, not a scaled or sheared matrix.
ROTATION_TOL = 1e-3


def write_calibration(group: CameraGroup, path: str | Path, extra: dict | None = None) -> None:
    """Write ``group`` (plus per-camera and global ``extra`` fields) atomically.

    ``extra`` may hold ``cameras: {name: {...}}`` merged into each camera, and any
    other top-level keys (``stereo``, ``metadata``).
    """
    extra = dict(extra or {})
    d = {"version": VERSION, "units": {"length": "mm", "pixels": "px"}, **group.to_dict()}
    for name, fields in (extra.pop("cameras", None) or {}).items():
        d["cameras"][name].update(fields)
    d.update(extra)
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=120))


def numbers(value, size: int, name: str, where: str, form: str) -> np.ndarray:
    """``value`` as ``size`` finite floats (flat), or a one-line :class:`Zf3dError`.

    Parameters
    ----------
    value : object
        The value read from the file.
    size : int
        Number of values expected.
    name : str
        The key in the file (for the message).
    where : str
        File and section (for the message).
    form : str
        What to give instead, e.g. ``"[tx, ty, tz] (mm)"``.
    """
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        a = None
    if a is None or value is None or a.size != size:
        raise Zf3dError(f"{where}: {name} must be {form}, got {short(value)}")
    if not np.isfinite(a).all():
        raise Zf3dError(
            f"{where}: {name} has a NaN or infinite value ({short(value)}); give {form}"
        )
    return a.ravel()


def check_intrinsics(K, where: str, name: str = "K") -> np.ndarray:
    """The intrinsic matrix (3, 3): finite, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``,
    ``fx, fy > 0`` (so never singular); else a one-line :class:`Zf3dError`."""
    form = "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (px)"
    K = numbers(K, 9, name, where, form).reshape(3, 3)
    if not np.allclose(K[[1, 2, 2], [0, 0, 1]], 0, atol=1e-9) or abs(K[2, 2] - 1) > 1e-9:
        raise Zf3dError(f"{where}: {name} must be {form}, got rows 2-3 {short(K[1:].tolist())}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise Zf3dError(
            f"{where}: {name} has focal lengths fx = {K[0, 0]:g}, fy = {K[1, 1]:g}; both must be "
            "> 0 px (the matrix is singular or flipped)"
        )
    return K


def check_distortion(dist, where: str, name: str = "dist") -> np.ndarray:
    """OpenCV distortion coefficients: finite, 0, 4, 5, 8, 12 or 14 of them."""
    form = "a list of 0, 4, 5, 8, 12 or 14 numbers (k1, k2, p1, p2[, k3, ...])"
    try:
        n = np.asarray(dist, dtype=np.float64).size
    except (TypeError, ValueError, OverflowError):
        n = -1
    if n not in DIST_LENGTHS:
        raise Zf3dError(f"{where}: {name} must be {form}, got {short(dist)}")
    return numbers(dist, n, name, where, form)


def check_rotation(R, where: str, name: str = "R") -> np.ndarray:
    """A 3 x 3 rotation matrix (orthonormal, det +1, within :data:`ROTATION_TOL`)."""
    form = "a 3 x 3 rotation matrix (world to camera)"
    R = numbers(R, 9, name, where, form).reshape(3, 3)
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: err is inf, reported
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        det = float(np.linalg.det(R))
    if err > ROTATION_TOL or det < 0:
        raise Zf3dError(
            f"{where}: {name} is not a rotation matrix (max |R R^T - I| = {err:.3g}, det "
            f"{det:.3g}); give an orthonormal 3 x 3 matrix with det +1"
        )
    return R


def check_image_size(size, where: str, name: str = "image_size") -> tuple[int, int]:
    """``(width, height)``: two whole numbers >= 0 px (0 x 0: unknown)."""
    form = "[width, height] in px (whole numbers >= 0)"
    a = numbers(size, 2, name, where, form)
    if (a < 0).any() or (a != np.round(a)).any() or (a > 2**31 - 1).any():
        raise Zf3dError(f"{where}: {name} must be {form}, got {short(size)}")
    return int(a[0]), int(a[1])


def check_interface(d, where: str) -> None:
    """The numbers of an ``interface`` entry: finite (the rest is checked by
    :class:`~zf3d.refraction.Interface`)."""
    if not isinstance(d, dict):
        raise Zf3dError(
            f"{where}: interface must be a mapping with point, normal (3 values each, mm), "
            f"n_outer, n_inner, glass_mm, n_glass; got {short(d)}"
        )
    for key in ("point", "normal"):
        if key in d:
            numbers(d[key], 3, f"interface {key}", where, "3 numbers (world frame, mm)")
    for key in ("n_outer", "n_inner", "glass_mm", "n_glass"):
        v = d.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise Zf3dError(f"{where}: interface {key} must be a number, got {short(v)}")
        numbers(v, 1, f"interface {key}", where, "a finite number")


def shown_name(name: str) -> str:
    """A camera name for a message: as is when plain, else quoted (control characters)."""
    return name if re.fullmatch(r"[\w.:-]+", name) else short(name)


def _check_camera(name, d, where: str) -> None:
    """The fields of one ``cameras`` entry, as :meth:`Camera.from_dict` reads them."""
    if not isinstance(name, str) or not name:
        raise Zf3dError(f"{where}: camera name {short(name)} is not a text name; use the view name")
    where = f"{where}: camera {shown_name(name)}"
    if not isinstance(d, dict):
        raise Zf3dError(
            f"{where}: expected a mapping with K, dist, R, t, image_size; got {short(d)}"
        )
    if "K" not in d:
        raise Zf3dError(f"{where}: K (3 x 3 intrinsic matrix) is missing; add it")
    check_intrinsics(d["K"], where)
    if "dist" in d:
        check_distortion(d["dist"], where)
    if "R" in d:
        check_rotation(d["R"], where)
    if "t" in d:
        numbers(d["t"], 3, "t", where, "[tx, ty, tz] (world to camera, mm)")
    if "image_size" in d:
        check_image_size(d["image_size"], where)
    if d.get("interface") is not None:
        check_interface(d["interface"], where)


def read_calibration(path: str | Path) -> CameraGroup:
    """Read ``calibration.yaml`` into a :class:`~zf3d.camera.CameraGroup`.

    Raises
    ------
    Zf3dError
        Not YAML, another version, or a camera whose ``K`` (finite, ``fx, fy > 0``),
        ``dist`` (0, 4, 5, 8, 12 or 14 coefficients), ``R`` (a rotation), ``t`` (3 values),
        ``image_size`` (two whole numbers >= 0) or ``interface`` is invalid.
    """
    d = load_yaml(Path(path))
    version = d.get("version")
    if isinstance(version, bool) or version != VERSION:
        raise Zf3dError(
            f"{path}: calibration version {short(version)} is not supported (expected "
            f"{VERSION}); re-run zf3d calibrate"
        )
    cams = d.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise Zf3dError(
            f"{path}: 'cameras' must be a non-empty mapping of view name -> camera "
            f"(K, dist, R, t, image_size); got {short(cams)}"
        )
    for name, cam in cams.items():
        _check_camera(name, cam, str(path))
    if not isinstance(d.get("world", ""), str):
        raise Zf3dError(f"{path}: world must be text (e.g. 'camera:top'), got {short(d['world'])}")
    if not isinstance(d.get("metadata") or {}, dict):
        raise Zf3dError(f"{path}: metadata must be a mapping, got {short(d['metadata'])}")
    try:
        return CameraGroup.from_dict(d)
    except Zf3dError as exc:
        raise Zf3dError(f"{path}: {exc}") from exc

"""Monocular tracks in mm: 2D positions mapped onto the tank's swimming plane.

One calibrated camera cannot measure depth, but fish in a shallow tank swim near a known
plane. When the calibration's world frame comes from the experiment (``world:`` in
``experiment.yaml``: a board lying on the tank floor, or tank reference points), each 2D
position's back-projected ray (refracted at the flat interfaces of ``experiment.yaml``, as
in triangulation) is intersected with the world plane ``z = z_mm``; ``x, y`` on that plane
are the fish's position in mm.

Error budget: a fish at height ``h`` above the plane, seen at a distance ``D`` from the
camera and ``r`` off its optical axis, lands ``r h / D`` off (about 3 mm for h = 20 mm,
D = 600 mm, r = 100 mm); set ``z_mm`` to the typical swimming height.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from zf3d.camera import Camera
from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

DEFAULTS: dict = {"z_mm": 0.0}
COLUMNS = ["frame", "id", "x", "y", "n_in_blob", "coasting"]


def params_with_defaults(params: dict | None) -> dict:
    """The ``planar`` parameters with defaults, checked."""
    p = {**DEFAULTS, **(params or {})}
    unknown = sorted(set(p) - set(DEFAULTS))
    if unknown:
        known = ", ".join(DEFAULTS)
        raise Zf3dError(f"planar: unknown key(s) {', '.join(unknown)}; known: {known}")
    try:
        p["z_mm"] = float(p["z_mm"])
    except (TypeError, ValueError) as exc:
        raise Zf3dError(f"planar.z_mm = {p['z_mm']!r}: must be a number (mm)") from exc
    return p


def to_plane(camera: Camera, pixels: np.ndarray, z_mm: float = 0.0) -> np.ndarray:
    """Intersect the back-projected rays of pixels with the world plane ``z = z_mm``.

    Parameters
    ----------
    camera : zf3d.camera.Camera
        Calibrated camera, its pose in the world frame (mm), interfaces included.
    pixels : ndarray, shape (n, 2)
        Image points, px; NaN rows stay NaN.
    z_mm : float
        Height of the plane in the world frame, mm.

    Returns
    -------
    ndarray, shape (n, 2)
        ``x, y`` on the plane, mm; NaN where the ray is parallel to the plane or meets it
        behind the camera.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    out = np.full((len(pixels), 2), np.nan)
    ok = np.isfinite(pixels).all(axis=1)
    if not ok.any():
        return out
    origins, dirs = camera.rays(pixels[ok])
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z_mm - origins[:, 2]) / dz
    hit = (np.abs(dz) > 1e-9) & (s > 0)
    pts = origins + s[:, None] * dirs
    out[np.flatnonzero(ok)[hit]] = pts[hit, :2]
    return out


def tracks_on_plane(
    tracks2d: pd.DataFrame, camera: Camera, world: str, z_mm: float = 0.0
) -> pd.DataFrame:
    """A 2D track table (px) mapped onto the world plane ``z = z_mm`` (mm).

    Parameters
    ----------
    tracks2d : DataFrame
        ``frame, id, x, y`` (px), with ``n_in_blob, coasting`` when present.
    camera : zf3d.camera.Camera
    world : str
        The calibration's world frame (:attr:`zf3d.camera.CameraGroup.world`).
    z_mm : float

    Returns
    -------
    DataFrame
        ``frame, id, x, y`` (mm on the plane), ``n_in_blob``, ``coasting``; one row per
        input row, sorted by frame and id.

    Raises
    ------
    Zf3dError
        The camera's world is its own frame (no plane to map onto).
    """
    if world.startswith("camera:"):
        raise Zf3dError(
            f"planar: the calibration's world is camera {camera.name!r}'s own frame; define "
            "the tank in experiment.yaml (world: {board_image: STEM} for a board on the "
            "tank floor, or world: {references: ...}) and calibrate again"
        )
    t = tracks2d.sort_values(["frame", "id"]).reset_index(drop=True)
    xy = to_plane(camera, t[["x", "y"]].to_numpy(float), z_mm)
    out = pd.DataFrame({"frame": t["frame"], "id": t["id"], "x": xy[:, 0], "y": xy[:, 1]})
    out["n_in_blob"] = t["n_in_blob"] if "n_in_blob" in t else 1
    out["coasting"] = t["coasting"] if "coasting" in t else False
    bad = int(np.isnan(xy[:, 0]).sum() - np.isnan(t["x"].to_numpy(float)).sum())
    if bad:
        log.warning("planar: %d positions have rays that miss the plane z = %g mm", bad, z_mm)
    return out

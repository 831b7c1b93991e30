"""Import of 3D-ZeF benchmark calibrations (Pedersen et al., CVPR 2020).

A 3D-ZeF sequence folder holds, per camera (``cam1`` = top, ``cam2`` = front):

- ``camN_intrinsic.json``: ``K`` (3 x 3, px) and ``Distortion`` (14 OpenCV coefficients),
  JSON with ``/* ... */`` comments;
- ``camN_references.json``: four pixel <-> world correspondences (tank corners, world in cm).

World frame ("tank", mm): origin at a tank corner at the water surface, x and y along the
walls (0..290 mm), z is depth (0 at the surface, 150 mm at the bottom). The top camera
looks through the water surface (plane z = 0), the front camera through the front glass
(plane y = 290 mm); glass thickness is neglected, as the benchmark does.

The benchmark's own 3D ground truth was triangulated with these poses and a water index
of 1.33 (:data:`N_WATER_ZEF`): with it, refraction-aware triangulation of the
ground-truth pixels reproduces the ground truth to about 0.005 mm (median), against about
0.05 mm with 1.333 and 6-9 mm with a pinhole model.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import cv2
import numpy as np

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.refraction import N_AIR, Interface

log = logging.getLogger(__name__)

CAMERAS = {"cam1": "top", "cam2": "front"}
CM = 10.0  # mm per cm
N_WATER_ZEF = 1.33  # the benchmark's refractive index of water
IMAGE_SIZE = (2704, 1520)  # px, the benchmark's videos (the files do not say)
#: Interface plane per view in the tank frame, mm: (point, normal up to sign).
PLANES = {"top": ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0)), "front": ((0.0, 290.0, 0.0), (0.0, 1.0, 0.0))}


def read_json_with_comments(path: Path):
    """Parse a JSON file after removing ``/* ... */`` comments."""
    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found (expected a 3D-ZeF calibration file)")
    text = re.sub(r"/\*.*?\*/", "", path.read_text(), flags=re.S)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise Zf3dError(f"{path}: not valid JSON after removing /* */ comments ({exc})") from exc


def _intrinsics(path: Path) -> tuple[np.ndarray, np.ndarray]:
    d = read_json_with_comments(path)
    try:
        K = np.asarray(d["K"], dtype=np.float64).reshape(3, 3)
        dist = np.asarray(d["Distortion"], dtype=np.float64).ravel()
    except (KeyError, TypeError, ValueError) as exc:
        raise Zf3dError(f"{path}: needs 'K' (3 x 3) and 'Distortion' (14 values) ({exc})") from exc
    if dist.size not in (4, 5, 8, 12, 14):
        raise Zf3dError(f"{path}: {dist.size} distortion coefficients; expected 4-14 (OpenCV)")
    return K, dist


def _references(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (n, 2) px, world points (n, 3) mm) of a references file."""
    refs = read_json_with_comments(path)
    try:
        px = np.array([[r["camera"]["x"], r["camera"]["y"]] for r in refs], dtype=np.float64)
        world = np.array(
            [[r["world"]["x"], r["world"]["y"], r["world"]["z"]] for r in refs], dtype=np.float64
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise Zf3dError(
            f"{path}: expected a list of {{camera: {{x, y}}, world: {{x, y, z}}}} ({exc})"
        ) from exc
    if len(px) < 4:
        raise Zf3dError(f"{path}: {len(px)} references; a camera pose needs at least 4")
    return px, world * CM


def fit_pose(
    pixels: np.ndarray, world: np.ndarray, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares camera pose from point correspondences (iterative PnP).

    Parameters
    ----------
    pixels : ndarray, shape (n, 2)
        Distorted pixels, px.
    world : ndarray, shape (n, 3)
        World points, mm.
    K, dist : ndarray
        Intrinsics (3 x 3, px) and OpenCV distortion coefficients.

    Returns
    -------
    R : ndarray, shape (3, 3)
        World-to-camera rotation.
    t : ndarray, shape (3,)
        World-to-camera translation, mm.
    residuals : ndarray, shape (n,)
        Reprojection error per reference, px.
    """
    obj = np.ascontiguousarray(world, dtype=np.float64)
    img = np.ascontiguousarray(pixels, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise Zf3dError("solvePnP found no pose for the reference points")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    res = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), res


def read_zef_calibration(
    seq_dir: str | Path, n_water: float = N_WATER_ZEF, refraction: bool = True
) -> CameraGroup:
    """Read a 3D-ZeF sequence's calibration into a refraction-aware camera group.

    Parameters
    ----------
    seq_dir : str or Path
        Sequence folder with ``cam1_intrinsic.json``, ``cam1_references.json``,
        ``cam2_intrinsic.json``, ``cam2_references.json``.
    n_water : float
        Refractive index of the water (1.33, the value the benchmark's ground truth used).
    refraction : bool
        Attach the interfaces (water surface for ``top``, front glass for ``front``).

    Returns
    -------
    CameraGroup
        Cameras ``top`` (cam1) and ``front`` (cam2), world ``"tank"`` (mm, z = depth).
        ``metadata["pnp_residuals_px"]`` holds the per-reference PnP residuals per view.
    """
    seq = Path(seq_dir)
    if not seq.is_dir():
        raise Zf3dError(f"{seq}: 3D-ZeF sequence folder not found")
    cams, residuals = [], {}
    for key, view in CAMERAS.items():
        K, dist = _intrinsics(seq / f"{key}_intrinsic.json")
        px, world = _references(seq / f"{key}_references.json")
        R, t, res = fit_pose(px, world, K, dist)
        cam = Camera(view, K, dist, R, t, image_size=IMAGE_SIZE)
        if refraction:
            point, normal = PLANES[view]
            iface = Interface(point, normal, N_AIR, n_water)
            iface.normal = iface.oriented_normal(cam.center)  # towards the camera
            cam.interface = iface
        cams.append(cam)
        residuals[view] = np.round(res, 4).tolist()
        log.info(
            "3D-ZeF %s (%s): PnP mean residual %.2f px over %d references, centre %s mm",
            view,
            key,
            res.mean(),
            len(res),
            np.round(cam.center, 1).tolist(),
        )
    return CameraGroup(
        cams, world="tank", metadata={"source": "3D-ZeF", "pnp_residuals_px": residuals}
    )

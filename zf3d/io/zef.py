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
import pandas as pd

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


GT_VIEWS = {"top": "camT", "front": "camF"}


def detections_from_gt(gt: pd.DataFrame, prefix: str) -> pd.DataFrame:
    """Unlabelled detections of one view from a 3D-ZeF ``gt.txt`` table.

    Parameters
    ----------
    gt : DataFrame
        ``gt.txt`` as read (frames 1-based).
    prefix : str
        ``"camT"`` or ``"camF"``.

    Returns
    -------
    DataFrame
        ``frame`` (0-based), ``x, y`` (the head point, px), ``major, minor`` (the bounding box
        sides, px), ``angle`` (deg: 0 when the box is wider than tall, else 90) and
        ``occluded`` (the benchmark's flag); rows in frame order, shuffled within a frame
        so their order says nothing about identity.
    """
    cols = [f"{prefix}_{c}" for c in ("x", "y", "width", "height", "occlusion")]
    d = gt.dropna(subset=cols[:2])
    w, h = d[cols[2]].to_numpy(float), d[cols[3]].to_numpy(float)
    out = pd.DataFrame(
        {
            "frame": d["frame"].to_numpy(int) - 1,
            "x": d[cols[0]].to_numpy(float),
            "y": d[cols[1]].to_numpy(float),
            "major": np.maximum(w, h),
            "minor": np.minimum(w, h),
            "angle": np.where(w >= h, 0.0, 90.0),
            "occluded": d[cols[4]].fillna(0).to_numpy(int),
        }
    )
    # Sort by position within each frame: the benchmark lists fish by id.
    return out.sort_values(["frame", "x", "y"], kind="stable").reset_index(drop=True)


def import_sequence(seq_dir: str | Path, out: str | Path, n_water: float = 1.33) -> Path:
    """Turn a 3D-ZeF sequence into a zf3d experiment directory.

    Writes ``experiment.yaml`` (fish from the ids of ``gt.txt``, 60 fps, views top and
    front), ``calibration.yaml`` (:func:`read_zef_calibration`: tank frame in mm, the water
    surface and the front glass as refracting planes), ``detections/<view>.csv`` (unlabelled
    head points, :func:`detections_from_gt`) and ``gt/tracks3d.csv`` (mm, 0-based frames),
    ``gt/tracks2d/<view>.csv`` (head points). Written to a temporary sibling folder and
    moved into place, so a failure leaves nothing behind.

    Raises
    ------
    Zf3dError
        ``out`` exists, or the sequence lacks ``gt.txt`` or its calibration files.
    """
    import shutil
    import tempfile

    import yaml

    from zf3d.io.calibration import write_calibration

    seq, out = Path(seq_dir), Path(out)
    if out.exists():
        raise Zf3dError(f"{out}: already exists; delete it or pick another folder")
    gt_path = seq / "gt.txt"
    if not gt_path.is_file():
        raise Zf3dError(f"{gt_path}: not found; expected a 3D-ZeF sequence folder with gt.txt")
    group = read_zef_calibration(seq, n_water=n_water)
    gt = pd.read_csv(gt_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        fish = int(gt["id"].nunique())
        exp = {
            "fish": fish,
            "fps": 60.0,
            "views": list(GT_VIEWS),
            "tank_mm": [290.0, 290.0, 150.0],
            "notes": f"imported from 3D-ZeF {seq.resolve()}",
        }
        (tmp / "experiment.yaml").write_text(yaml.safe_dump(exp, sort_keys=False))
        write_calibration(group, tmp / "calibration.yaml", extra={"source": str(seq.resolve())})
        (tmp / "detections").mkdir()
        (tmp / "gt" / "tracks2d").mkdir(parents=True)
        for view, prefix in GT_VIEWS.items():
            detections_from_gt(gt, prefix).to_csv(tmp / "detections" / f"{view}.csv", index=False)
            g2 = gt.dropna(subset=[f"{prefix}_x"])
            pd.DataFrame(
                {
                    "frame": g2["frame"] - 1,
                    "id": g2["id"] - 1,
                    "x": g2[f"{prefix}_x"],
                    "y": g2[f"{prefix}_y"],
                }
            ).to_csv(tmp / "gt" / "tracks2d" / f"{view}.csv", index=False)
        pd.DataFrame(
            {
                "frame": gt["frame"] - 1,
                "id": gt["id"] - 1,
                "x": gt["3d_x"] * CM,
                "y": gt["3d_y"] * CM,
                "z": gt["3d_z"] * CM,
            }
        ).to_csv(tmp / "gt" / "tracks3d.csv", index=False)
        tmp.rename(out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    log.info("imported %s -> %s (%d fish, %d frames)", seq, out, fish, gt["frame"].nunique())
    return out

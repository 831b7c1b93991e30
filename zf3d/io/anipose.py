"""Import and export of the anipose / aniposelib ``calibration.toml`` format.

Layout::

    [cam_0]
    name = "back"
    size = [ 1280, 1024,]                  # width, height, px
    matrix = [ [ fx, 0, cx,], [ 0, fy, cy,], [ 0, 0, 1,],]
    distortions = [ k1, k2, p1, p2, k3,]   # OpenCV order
    rotation = [ rx, ry, rz,]              # Rodrigues, world -> camera
    translation = [ tx, ty, tz,]           # world -> camera, board units
    # fisheye = true                       # aniposelib's fisheye model (not supported)

    [metadata]

aniposelib's conventions are OpenCV's, like zf3d's: ``x_cam = R @ X + t``. Lengths are in
the unit of the board's square length; anipose boards are usually given in mm, so zf3d
reads them as mm (``length_scale`` converts otherwise).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import cv2
import numpy as np

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.calibration import (
    check_distortion,
    check_image_size,
    check_intrinsics,
    check_rotation,
    numbers,
    shown_name,
)
from zf3d.io.experiment import one_line, read_text, short
from zf3d.io.tables import atomic_path

NEEDS = "each [cam_N] needs matrix (3 x 3), rotation (3), translation (3), optionally distortions"


def read_anipose_toml(path: str | Path, length_scale: float = 1.0) -> CameraGroup:
    """Read an aniposelib ``calibration.toml``.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    length_scale : float
        mm per unit of the file's translations (1.0 when the board was measured in mm).

    Returns
    -------
    CameraGroup
        Cameras in ``cam_0, cam_1, ...`` order; world = aniposelib's world frame
        (``"anipose"``); the ``[metadata]`` table in ``metadata``.

    Raises
    ------
    Zf3dError
        Not UTF-8 TOML, no ``[cam_N]`` tables, a fisheye camera, or a ``matrix``,
        ``distortions``, ``rotation``, ``translation`` or ``size`` that is not a valid
        camera (see :func:`zf3d.io.calibration.check_intrinsics` and its siblings).
    """
    path = Path(path)
    text = read_text(path, "TOML")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise Zf3dError(f"{path}: not valid TOML ({one_line(exc, 150)}); fix the syntax") from exc
    except RecursionError as exc:
        # tomllib parses nested arrays and inline tables recursively
        raise Zf3dError(f"{path}: TOML nested too deeply to read; flatten it") from exc
    keys = sorted(
        (k for k in data if k.startswith("cam_") and k[4:].isdigit()), key=lambda k: int(k[4:])
    )
    if not keys:
        raise Zf3dError(f"{path}: no [cam_0], [cam_1], ... sections; not an anipose calibration")
    cams = []
    for k in keys:
        sec = data[k]
        if not isinstance(sec, dict):
            raise Zf3dError(f"{path}: {k} must be a [{k}] table, got {short(sec)}; {NEEDS}")
        name = sec.get("name", k)
        if not isinstance(name, str) or not name:
            raise Zf3dError(f"{path}: [{k}] name must be a text view name, got {short(name)}")
        where = f"{path}: [{k}] ({shown_name(name)})"
        fisheye = sec.get("fisheye", False)
        if not isinstance(fisheye, bool):
            raise Zf3dError(f"{where}: fisheye must be true or false, got {short(fisheye)}")
        if fisheye:
            raise Zf3dError(
                f"{where} uses aniposelib's fisheye model, which zf3d does not support; "
                "recalibrate with the pinhole model"
            )
        missing = [key for key in ("matrix", "rotation", "translation") if key not in sec]
        if missing:
            raise Zf3dError(f"{where}: {', '.join(missing)} missing; {NEEDS}")
        K = check_intrinsics(sec["matrix"], where, "matrix")
        dist = check_distortion(sec.get("distortions", np.zeros(5)), where, "distortions")
        rvec = numbers(sec["rotation"], 3, "rotation", where, "a Rodrigues vector [rx, ry, rz]")
        R = check_rotation(cv2.Rodrigues(rvec)[0], where, "rotation")
        t = numbers(sec["translation"], 3, "translation", where, "[tx, ty, tz]") * length_scale
        size = check_image_size(sec.get("size", (0, 0)), where, "size")
        cams.append(Camera(name, K, dist, R, t, size))
    names = [c.name for c in cams]
    if len(set(names)) != len(names):
        raise Zf3dError(f"{path}: camera names {short(names, 200)} are not unique; rename them")
    meta = data.get("metadata", {})
    if not isinstance(meta, dict):
        raise Zf3dError(f"{path}: metadata must be a [metadata] table, got {short(meta)}")
    return CameraGroup(cams, world="anipose", metadata=dict(meta))


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list | tuple | np.ndarray):
        return "[ " + " ".join(_fmt(x) + "," for x in v) + "]"
    raise Zf3dError(f"anipose TOML: cannot write a value of type {type(v).__name__}")


def write_anipose_toml(group: CameraGroup, path: str | Path, length_scale: float = 1.0) -> None:
    """Write ``group`` as an aniposelib ``calibration.toml`` (atomically).

    Parameters
    ----------
    group : CameraGroup
        Cameras; their interfaces, if any, are not representable and are dropped.
    path : str or Path
        The TOML file to write.
    length_scale : float
        mm per unit of the file's translations (as for :func:`read_anipose_toml`).

    Scalar ``metadata`` entries (str, int, float, bool) go to ``[metadata]``.
    """
    lines = []
    for i, cam in enumerate(group.cameras):
        lines += [
            f"[cam_{i}]",
            f"name = {_fmt(cam.name)}",
            f"size = {_fmt([int(v) for v in cam.image_size])}",
            f"matrix = {_fmt([list(map(float, row)) for row in cam.K])}",
            f"distortions = {_fmt([float(v) for v in cam.dist])}",
            f"rotation = {_fmt([float(v) for v in cam.rvec])}",
            f"translation = {_fmt([float(v) / length_scale for v in cam.t])}",
            "",
        ]
    lines.append("[metadata]")
    for k, v in (group.metadata or {}).items():
        if isinstance(v, str | int | float | bool) and not isinstance(v, dict):
            key = k if k.replace("_", "").replace("-", "").isalnum() else _fmt(str(k))
            lines.append(f"{key} = {_fmt(v)}")
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")

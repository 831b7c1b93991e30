"""World frame of a calibration: tank reference points or a board image (``world:``).

A calibration (:func:`zf3d.calibrate.calibrate`) is expressed in the first camera's frame.
``experiment.yaml`` may define another world frame, in mm, in one of two forms::

    world:                      # (a) pixel <-> world references (e.g. tank corners)
      references:
        top:   {pixels: [[u, v], ...], points_mm: [[x, y, z], ...]}   # >= 4 per view
        front: {pixels: [...], points_mm: [...]}

    world: {board_image: board_03}   # (b) the board in calib/<view>/board_03.* (first view
                                     #     that has it): origin at its first corner, x and y
                                     #     along the board, z its normal (OpenCV board frame)

For a world change ``X_new = R @ X_old + t`` a camera ``x_cam = R_c @ X_old + t_c`` becomes
``R_c @ R.T`` and ``t_c - R_c @ R.T @ t`` (:func:`transform_group`). ``(R, t)`` is the
least-squares fit of the reprojection error of all references over the listed cameras,
which stay rigid (:func:`world_transform`); with one camera it is that camera's iterative
PnP pose.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from zf3d.camera import CameraGroup
from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

MIN_REFERENCES = 4


def references_from_spec(spec: dict, where: str = "world") -> dict[str, tuple]:
    """Pixel <-> world correspondences of a ``world: {references: ...}`` entry.

    Parameters
    ----------
    spec : dict
        The ``world`` entry: ``{"references": {view: {"pixels": [[u, v], ...],
        "points_mm": [[x, y, z], ...]}}}``.
    where : str
        Names the entry in error messages (e.g. the experiment.yaml path).

    Returns
    -------
    dict
        ``{view: (pixels (n, 2) px, points (n, 3) mm)}``, ``n >= 4``.

    Raises
    ------
    Zf3dError
        No references, or a view with mismatched or fewer than 4 correspondences.
    """
    refs = (spec or {}).get("references") or {}
    if not refs:
        raise Zf3dError(f"{where}: world.references lists no view; add pixels and points_mm")
    out = {}
    for view, r in refs.items():
        try:
            px = np.asarray(r["pixels"], dtype=np.float64).reshape(-1, 2)
            pts = np.asarray(r["points_mm"], dtype=np.float64).reshape(-1, 3)
        except (KeyError, TypeError, ValueError) as exc:
            raise Zf3dError(
                f"{where}: world.references.{view} needs pixels [[u, v], ...] and points_mm "
                f"[[x, y, z], ...] ({exc})"
            ) from exc
        if len(px) != len(pts):
            raise Zf3dError(
                f"{where}: world.references.{view} has {len(px)} pixels but {len(pts)} "
                "points_mm; give one world point per pixel"
            )
        if len(px) < MIN_REFERENCES:
            raise Zf3dError(
                f"{where}: world.references.{view} has {len(px)} correspondences; a camera "
                f"pose needs at least {MIN_REFERENCES}"
            )
        out[str(view)] = (px, pts)
    return out


def board_references(calib_dir: Path, views: list[str], stem: str, board: dict) -> dict[str, tuple]:
    """The board of a calibration image as world references (``world: {board_image}``).

    Parameters
    ----------
    calib_dir : Path
        The experiment's ``calib`` folder (images in ``calib/<view>/``).
    views : list of str
        Views in order; the first whose folder holds ``STEM.*`` is used.
    stem : str
        File name of the image without extension.
    board : dict
        Board spec (:func:`zf3d.calibrate.board_object_points`).

    Returns
    -------
    dict
        ``{view: (pixels (n, 2) px, board points (n, 3) mm, z = 0)}`` for that one view.

    Raises
    ------
    Zf3dError
        No view has the image, or the board is not found in it.
    """
    from zf3d.calibrate import board_object_points, detect_board
    from zf3d.io.experiment import image_files

    for view in views:
        folder = Path(calib_dir) / view
        if not folder.is_dir():
            continue
        files = [f for f in image_files(folder) if f.stem == stem]
        if not files:
            continue
        img = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
        found = None if img is None else detect_board(img, board, return_ids=True)
        if found is None:
            raise Zf3dError(
                f"{files[0]}: world.board_image: no {board['cols']}x{board['rows']} board "
                "found in this image; pick another board_image"
            )
        px, ids = found
        return {view: (px, board_object_points(board)[ids])}
    raise Zf3dError(
        f"{calib_dir}: world.board_image {stem!r}: no calib/<view>/{stem}.* image in the views "
        f"{views}; use the file name (without extension) of a board image"
    )


def _project_world(group: CameraGroup, view: str, points_world, R, t) -> np.ndarray:
    """Pixels of world points through a calibration-frame camera, given X_world = R X + t."""
    cam = group[view]
    X = (np.asarray(points_world) - t) @ R  # R.T @ (X_world - t), row-wise
    px, _ = cv2.projectPoints(X, cam.rvec, cam.t, cam.K, cam.dist)
    return px.reshape(-1, 2)


def world_transform(
    group: CameraGroup, references: dict[str, tuple]
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The world <- calibration-frame transform that best fits the references.

    Parameters
    ----------
    group : CameraGroup
        Calibrated cameras in their own frame (pinhole; interfaces are ignored).
    references : dict
        ``{view: (pixels (n, 2) px, world points (n, 3) mm)}``, see
        :func:`references_from_spec` and :func:`board_references`.

    Returns
    -------
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        ``X_world = R @ X_calib + t``, mm.
    residuals : dict
        ``{view: ndarray (n,)}``, reprojection error per reference, px.

    Raises
    ------
    Zf3dError
        A reference view that is not a calibrated camera, or no PnP solution.
    """
    from zf3d.io.zef import fit_pose

    for view in references:
        if view not in group.names:
            raise Zf3dError(
                f"world.references: view {view!r} is not a calibrated camera "
                f"({group.names}); use one of those names"
            )
    # Start from the camera with the most references: its PnP pose in the world frame.
    first = max(references, key=lambda v: len(references[v][0]))
    cam = group[first]
    px, pts = references[first]
    try:
        Rw, tw, _ = fit_pose(px, pts, cam.K, cam.dist)
    except Zf3dError as exc:
        raise Zf3dError(f"world.references.{first}: {exc}; check pixels and points_mm") from exc
    # x_cam = Rw X_world + tw = R_c X_calib + t_c  =>  X_world = Rw^T R_c X + Rw^T (t_c - tw).
    R0, t0 = Rw.T @ cam.R, Rw.T @ (cam.t - tw)
    views = list(references)

    def residuals(x):
        R = cv2.Rodrigues(x[:3])[0]
        return np.concatenate(
            [
                (_project_world(group, v, references[v][1], R, x[3:]) - references[v][0]).ravel()
                for v in views
            ]
        )

    x0 = np.r_[cv2.Rodrigues(R0)[0].ravel(), t0]
    sol = least_squares(residuals, x0, method="lm", xtol=1e-12, ftol=1e-12)
    R, t = cv2.Rodrigues(sol.x[:3])[0], sol.x[3:].copy()
    res = {
        v: np.linalg.norm(
            _project_world(group, v, references[v][1], R, t) - references[v][0], axis=1
        )
        for v in views
    }
    return R, t, res


def transform_group(group: CameraGroup, R: np.ndarray, t: np.ndarray, world: str) -> CameraGroup:
    """The cameras re-expressed in a new world frame.

    Parameters
    ----------
    group : CameraGroup
        Cameras in the old frame.
    R : ndarray, shape (3, 3)
    t : ndarray, shape (3,)
        ``X_new = R @ X_old + t``, mm.
    world : str
        Name of the new frame (``"tank"``, ``"board:STEM"``).

    Returns
    -------
    CameraGroup
        New cameras (``R_c @ R.T``, ``t_c - R_c @ R.T @ t``); interfaces are dropped (they
        are given in the world frame and applied afterwards); metadata is copied.
    """
    R, t = np.asarray(R, float), np.asarray(t, float)
    cams = []
    for c in group.cameras:
        Rn = c.R @ R.T
        cams.append(replace(c, R=Rn, t=c.t - Rn @ t, interface=None))
    return CameraGroup(cams, world=world, metadata=dict(group.metadata))


def apply_world(
    group: CameraGroup, spec: dict | None, calib_dir: Path, board: dict | None, where: str
) -> tuple[CameraGroup, dict]:
    """Re-express a calibration in the frame a ``world:`` entry defines.

    Parameters
    ----------
    group : CameraGroup
        Calibrated cameras (first camera's frame).
    spec : dict or None
        The ``world`` entry of experiment.yaml; None or empty keeps ``group`` unchanged.
    calib_dir : Path
        The experiment's ``calib`` folder (for ``board_image``).
    board : dict or None
        Board spec (for ``board_image``).
    where : str
        The experiment.yaml path, for error messages.

    Returns
    -------
    group : CameraGroup
        In the new frame, ``world`` ``"tank"`` (references) or ``"board:STEM"``.
    info : dict
        ``{"frame", "R", "t" (world <- calibration frame, mm), "residuals_px": {view:
        [...]}, "mean_residual_px": {view: float}}``; empty when ``spec`` is empty.
    """
    if not spec:
        return group, {}
    if "board_image" in spec:
        if board is None:
            raise Zf3dError(f"{where}: world.board_image needs a board entry")
        stem = str(spec["board_image"])
        refs = board_references(calib_dir, group.names, stem, board)
        frame = f"board:{stem}"
    elif "references" in spec:
        refs = references_from_spec(spec, where)
        frame = "tank"
    else:
        raise Zf3dError(
            f"{where}: world needs either references (pixel <-> world points per view) or "
            "board_image (a board image stem)"
        )
    R, t, res = world_transform(group, refs)
    new = transform_group(group, R, t, frame)
    info = {
        "frame": frame,
        "R": np.round(R, 12).tolist(),
        "t": np.round(t, 9).tolist(),
        "residuals_px": {v: np.round(r, 4).tolist() for v, r in res.items()},
        "mean_residual_px": {v: round(float(r.mean()), 4) for v, r in res.items()},
    }
    for v, r in res.items():
        log.info(
            "world %s: %s mean residual %.2f px (max %.2f) over %d references",
            frame,
            v,
            r.mean(),
            r.max(),
            len(r),
        )
    return new, info

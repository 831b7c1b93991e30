"""Camera calibration from board images: intrinsics per view, extrinsics for stereo.

Pipeline (:func:`calibrate`):

1. Read up to ``max_images`` board images per view (a folder ``calib/<view>/`` or a video
   ``calib/<view>.mp4``, sampled evenly).
2. Detect the board (checkerboard or ChArUco) in every image (:func:`detect_board`).
3. Intrinsics per view with ``cv2.calibrateCamera``; images whose reprojection RMS exceeds
   ``max(max_image_rms_px, 3 x median)`` are dropped and the camera is recalibrated once.
4. With two or more views: pairwise ``cv2.stereoCalibrate`` (intrinsics fixed) on images
   both views saw at the same instant, chained over the view graph, then a joint bundle
   adjustment of all camera and board poses (``scipy.optimize.least_squares``, Huber loss,
   intrinsics fixed, first camera fixed at the identity).

Images of two views are "the same instant" when their file stems match once the view
name is removed (``calib/top/007.png`` and ``calib/front/007.png``, or
``top-0012-3.jpg`` and ``side-0012-3.jpg``). Frames sampled from calibration videos are
matched by frame index.

World frame: the first view's camera (``R = I``, ``t = 0``), units mm (set by
``square_mm``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from scipy import sparse
from scipy.optimize import least_squares
from tqdm import tqdm

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.experiment import VIDEO_EXTS, image_files
from zf3d.io.video import FrameSource

log = logging.getLogger(__name__)

DEFAULTS = {
    "max_image_rms_px": 1.0,
    "max_images": 40,
    "fix_k3": True,
    "refine_intrinsics": True,
    "distortion": "standard",
}
DISTORTION_MODELS = ("standard", "rational")  # k1 k2 p1 p2 k3; + k4 k5 k6 (wide-angle lenses)
MIN_IMAGES = 3
MAX_DENSE_PARAMS = 1500  # bundle adjustment: dense exact solver up to this many unknowns
MIN_CHARUCO_CORNERS = 6
SEPARATORS = "-_. "


# -- results ------------------------------------------------------------------------------
@dataclass
class CalibrationResult:
    """Output of :func:`calibrate`.

    Attributes
    ----------
    group : CameraGroup
        Calibrated cameras; world frame = first view's camera (``R = I``, ``t = 0``), mm.
    extra : dict
        Quality figures for ``write_calibration(group, path, extra=extra)``::

            {"cameras": {view: {"rms_px", "n_images", "dropped": [stems],
                                "stereo_rms_px" (stereo only)}},
             "stereo": {"rms_px", "pairs": {"a-b": {"rms_px", "n_pairs"}}},  # stereo only
             "board": {...board spec...}}
    per_image : pandas.DataFrame
        One row per image tried: ``view``, ``image`` (file stem), ``rms_px`` (NaN when no
        board was found), ``used`` (bool), ``reason`` ("" when used).
    corners : dict
        ``{view: ndarray (n, 2)}``, every detected corner of the view (px), for QC.
    """

    group: CameraGroup
    extra: dict
    per_image: pd.DataFrame
    corners: dict = field(default_factory=dict)


@dataclass
class _Detection:
    """One board seen in one image (internal)."""

    stem: str
    key: str
    obj: np.ndarray  # (n, 3) mm, board frame
    img: np.ndarray  # (n, 2) px
    ids: np.ndarray  # (n,) corner ids


# -- boards -------------------------------------------------------------------------------
def _board_type(board: dict) -> str:
    kind = board.get("type")
    if kind not in ("checkerboard", "charuco"):
        raise Zf3dError(
            f"board type {kind!r} is not supported; use 'checkerboard' or 'charuco' "
            "in experiment.yaml (board: type)"
        )
    return kind


@lru_cache(maxsize=8)
def _charuco(cols: int, rows: int, square_mm: float, marker_mm: float, dictionary: str):
    """(CharucoBoard, CharucoDetector) for a board spec, cached."""
    code = getattr(cv2.aruco, dictionary, None)
    if not isinstance(code, int):
        raise Zf3dError(
            f"board dictionary {dictionary!r} is not an OpenCV ArUco dictionary; "
            "use a name like DICT_4X4_1000 (board: dictionary)"
        )
    dic = cv2.aruco.getPredefinedDictionary(code)
    cb = cv2.aruco.CharucoBoard((cols, rows), float(square_mm), float(marker_mm), dic)
    return cb, cv2.aruco.CharucoDetector(cb)


def _charuco_from_spec(board: dict):
    if "marker_mm" not in board:
        raise Zf3dError(
            "charuco board needs marker_mm (marker side, mm); add it to the board in "
            "experiment.yaml, e.g. marker_mm: 18.75"
        )
    return _charuco(
        int(board["cols"]),
        int(board["rows"]),
        float(board["square_mm"]),
        float(board["marker_mm"]),
        str(board.get("dictionary", "DICT_4X4_1000")),
    )


def board_object_points(board: dict) -> np.ndarray:
    """Board corners in the board frame.

    Parameters
    ----------
    board : dict
        Board spec: ``type`` (checkerboard | charuco), ``cols``, ``rows``, ``square_mm``
        (and ``marker_mm``, ``dictionary`` for ChArUco). For a checkerboard ``cols`` x
        ``rows`` counts inner corners; for ChArUco it counts squares.

    Returns
    -------
    ndarray, shape (n, 3)
        Corner coordinates, mm, ``z = 0``; row ``i`` is corner id ``i``. Checkerboard:
        ``n = cols * rows``, ordered row by row (OpenCV's order). ChArUco:
        ``n = (cols - 1) * (rows - 1)`` chessboard corners of ``cv2.aruco.CharucoBoard``.
    """
    if _board_type(board) == "charuco":
        cb, _ = _charuco_from_spec(board)
        return np.asarray(cb.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    cols, rows, sq = int(board["cols"]), int(board["rows"]), float(board["square_mm"])
    i = np.arange(cols * rows)
    return np.column_stack([(i % cols) * sq, (i // cols) * sq, np.zeros(len(i))])


def detect_board(
    gray: np.ndarray, board: dict, return_ids: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray] | None:
    """Find the calibration board in one image.

    Parameters
    ----------
    gray : ndarray, shape (height, width)
        Grayscale image, uint8 (a BGR image is converted).
    board : dict
        Board spec, see :func:`board_object_points`.
    return_ids : bool
        Also return the corner ids (rows of :func:`board_object_points`).

    Returns
    -------
    corners : ndarray, shape (n, 2), or None
        Sub-pixel corner positions, px; None when no (usable) board is found. A
        checkerboard gives all ``cols * rows`` corners (ids ``0..n-1``); a ChArUco board
        may be partial (at least 6 corners, not all on one line).
    (corners, ids) : tuple
        When ``return_ids`` is True; ``ids`` has shape (n,), int.
    """
    gray = np.asarray(gray)
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if _board_type(board) == "charuco":
        found = _detect_charuco(gray, board)
    else:
        found = _detect_checkerboard(gray, board)
    if found is None:
        return None
    return found if return_ids else found[0]


def _detect_checkerboard(gray: np.ndarray, board: dict):
    """Checkerboard corners: ``findChessboardCornersSB`` (or the classic detector), then
    ``cornerSubPix``.

    The sub-pixel step matters: on oblique boards the sector-based corners of
    ``findChessboardCornersSB`` are biased by up to ~0.6 px (mean ~0.04 px per image on
    the synthetic boards), which shifts a camera ~1.5 mm over a 900 mm baseline; the
    gradient-orthogonality refinement cuts the bias about threefold.
    """
    size = (int(board["cols"]), int(board["rows"]))
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
    if not ok or corners is None:
        ok, corners = cv2.findChessboardCorners(
            gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not ok or corners is None:
            return None
    pts = np.asarray(corners, dtype=np.float64).reshape(size[1], size[0], 2)
    if not _alternates(gray, pts):
        # a grid laid across the squares: a wrong rows x cols can give one
        log.info(
            "a %dx%d grid was found whose squares do not alternate dark / light; ignored "
            "(check the board's cols / rows)",
            size[0],
            size[1],
        )
        return None
    # Sub-pixel window (half side) a third of the smallest corner spacing, 2..15 px.
    spacing = min(
        np.linalg.norm(np.diff(pts, axis=1), axis=2).min(),
        np.linalg.norm(np.diff(pts, axis=0), axis=2).min(),
    )
    win = int(np.clip(spacing / 3, 2, 15))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    refined = cv2.cornerSubPix(
        gray, pts.reshape(-1, 1, 2).astype(np.float32), (win, win), (-1, -1), crit
    )
    pts = np.asarray(refined, dtype=np.float64).reshape(-1, 2)
    return pts, np.arange(len(pts))


def _alternates(gray: np.ndarray, pts: np.ndarray, min_agree: float = 0.9) -> bool:
    """Whether the squares around the detected corners alternate dark / light.

    ``findChessboardCornersSB`` can report a grid of the requested size on an oblique
    board of another size, taking the board's outer edge for a row of inner corners. On a
    real detection every cell between four neighbouring corners is a square, dark and
    light in checkerboard order, and so is the ring of cells just outside the inner
    corners (the board's outer squares); on such a false one, one side of that ring is
    the white margin.

    Parameters
    ----------
    gray : ndarray, shape (h, w)
    pts : ndarray, shape (rows, cols, 2)
        Detected corners, px.
    min_agree : float
        Fraction of the inner cells, and of each side of the outer ring, that must follow
        the checkerboard order (cells outside the image are not counted).
    """
    # one more row and column of corners on every side, extrapolated
    ext = np.concatenate([2 * pts[:1] - pts[1:2], pts, 2 * pts[-1:] - pts[-2:-1]], axis=0)
    ext = np.concatenate([2 * ext[:, :1] - ext[:, 1:2], ext, 2 * ext[:, -1:] - ext[:, -2:-1]], 1)
    centre = 0.25 * (ext[:-1, :-1] + ext[1:, :-1] + ext[:-1, 1:] + ext[1:, 1:])
    size = np.linalg.norm(ext[1:, 1:] - ext[:-1, :-1], axis=-1)
    h, w = gray.shape[:2]
    val = np.full(centre.shape[:2], np.nan)
    for (i, j), r in np.ndenumerate(np.maximum(1, (0.125 * size).astype(int))):
        x0, y0 = np.round(centre[i, j]).astype(int)
        if r <= x0 < w - r and r <= y0 < h - r:
            val[i, j] = gray[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1].mean()
    known = np.isfinite(val)
    parity = (np.add.outer(np.arange(val.shape[0]), np.arange(val.shape[1])) % 2).astype(bool)
    dark = val < np.median(val[1:-1, 1:-1])
    inner = (dark == parity)[1:-1, 1:-1]
    if inner.mean() < 0.5:  # the other colour order
        parity, inner = ~parity, ~inner
    if inner.mean() < min_agree:
        return False
    # Outer cells: lenient thresholds (extrapolated cells straddle the board's edge in
    # perspective), but a dark square must not be as light as the light ones.
    lo = np.median(val[1:-1, 1:-1][parity[1:-1, 1:-1]])
    hi = np.median(val[1:-1, 1:-1][~parity[1:-1, 1:-1]])
    ok = np.where(parity, val < lo + 0.75 * (hi - lo), val > lo + 0.25 * (hi - lo))
    for side in (np.s_[0, :], np.s_[-1, :], np.s_[:, 0], np.s_[:, -1]):
        k = known[side]
        if k.sum() >= 3 and np.mean(ok[side][k]) < min_agree - 0.15:
            return False
    return True


def _detect_charuco(gray: np.ndarray, board: dict):
    cb, det = _charuco_from_spec(board)
    ch_corners, ch_ids, _, _ = det.detectBoard(gray)
    if ch_ids is None or len(ch_ids) < MIN_CHARUCO_CORNERS:
        return None
    ids = np.asarray(ch_ids, dtype=int).ravel()
    pts = np.asarray(ch_corners, dtype=np.float64).reshape(-1, 2)
    ncols = int(board["cols"]) - 1
    if len(np.unique(ids % ncols)) < 2 or len(np.unique(ids // ncols)) < 2:
        return None  # collinear corners: no pose
    return pts, ids


# -- image input --------------------------------------------------------------------------
def _instant_key(stem: str, view: str) -> str:
    """The part of an image stem naming the instant (the view name removed)."""
    key = stem
    if key.lower().startswith(view.lower()) and len(key) > len(view):
        key = key[len(view) :].lstrip(SEPARATORS)
    elif key.lower().endswith(view.lower()) and len(key) > len(view):
        key = key[: -len(view)].rstrip(SEPARATORS)
    return key or stem


def _even(n: int, k: int) -> np.ndarray:
    """At most ``k`` evenly spaced indices in ``range(n)``."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


def _read_images(source: Path, max_images: int):
    """Yield (stem, gray image) for up to ``max_images`` images of ``source``."""
    if source.is_dir():
        files = image_files(source)
        if not files:
            raise Zf3dError(
                f"{source}: no board images (png, jpg, ...) in this folder; add them or "
                "remove the folder"
            )
        files = [files[i] for i in _even(len(files), max_images)]
        size = None
        for f in tqdm(files, desc=f"detect {source.name}", unit="img", leave=False):
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise Zf3dError(f"{f}: not a readable image; remove or replace it")
            if size is None:
                size = img.shape
            elif img.shape != size:
                raise Zf3dError(
                    f"{f}: image size {img.shape[1]}x{img.shape[0]} differs from the other "
                    f"board images of this view ({size[1]}x{size[0]}); use one camera "
                    "resolution per view"
                )
            yield f.stem, img
        return
    src = FrameSource(source)
    idx = sorted(
        set(
            np.linspace(0, src.n_frames - 1, max(1, min(max_images, src.n_frames)))
            .round()
            .astype(int)
            .tolist()
        )
    )
    frames = src.sample(max_images)
    for i, img in tqdm(
        zip(idx, frames, strict=False),
        total=len(frames),
        desc=f"detect {source.name}",
        unit="img",
        leave=False,
    ):
        yield f"frame{i:06d}", img


# -- geometry helpers -----------------------------------------------------------------------
def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(a) - np.asarray(b)) ** 2, axis=-1))))


def _project(obj, rvec, tvec, cam: Camera) -> np.ndarray:
    px, _ = cv2.projectPoints(np.asarray(obj, np.float64), rvec, tvec, cam.K, cam.dist)
    return px.reshape(-1, 2)


def _pose(det: _Detection, cam: Camera, img: np.ndarray | None = None):
    """Board-to-camera pose (R (3, 3), t (3,)) by PnP."""
    img = det.img if img is None else img
    ok, rvec, tvec = cv2.solvePnP(
        det.obj.astype(np.float64),
        img.astype(np.float64),
        cam.K,
        cam.dist,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def _rot_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


# -- intrinsics -----------------------------------------------------------------------------
def _calibrate_intrinsics(
    view: str, dets: list[_Detection], size, max_rms: float, rows: list, flags: int = 0
):
    """Calibrate one camera, dropping outlier images once. Returns (Camera, dets, info)."""

    def run(ds):
        obj = [d.obj.astype(np.float32) for d in ds]
        img = [d.img.astype(np.float32).reshape(-1, 1, 2) for d in ds]
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
        # OpenCV pads to 14 coefficients; keep those of the model (5, or 8 when rational)
        n_dist = 8 if flags & cv2.CALIB_RATIONAL_MODEL else 5
        cam = Camera(view, K, dist.ravel()[:n_dist], image_size=size)
        per = [
            _rms(_project(d.obj, r, t, cam), d.img)
            for d, r, t in zip(ds, rvecs, tvecs, strict=True)
        ]
        return float(rms), cam, np.array(per)

    rms, cam, per = run(dets)
    thr = max(max_rms, 3 * float(np.median(per)))
    bad = per > thr
    dropped: dict[str, str] = {}
    if bad.any():
        for d, e in zip(dets, per, strict=True):
            if e > thr:
                dropped[d.stem] = f"rms {e:.2f} px > {thr:.2f} px"
                log.info("%s: dropping board image %s (%s)", view, d.stem, dropped[d.stem])
        keep = [d for d, b in zip(dets, bad, strict=True) if not b]
        if len(keep) < MIN_IMAGES:
            raise Zf3dError(
                f"view {view}: only {len(keep)} board images left after dropping "
                f"{len(dropped)} with reprojection RMS > {thr:.2f} px (need {MIN_IMAGES}); "
                "take more, sharper board images or raise calibrate.max_image_rms_px"
            )
        bad_rms = dict(zip([d.stem for d in dets], per, strict=True))
        rms, cam, per = run(keep)
        dets = keep
    else:
        bad_rms = {}
    final = dict(zip([d.stem for d in dets], per, strict=True))
    for row in rows:
        if row["view"] != view or row["reason"]:
            continue
        if row["image"] in dropped:
            row.update(
                rms_px=float(bad_rms[row["image"]]), used=False, reason=dropped[row["image"]]
            )
        elif row["image"] in final:
            row.update(rms_px=float(final[row["image"]]), used=True)
    log.info(
        "%s: intrinsic RMS %.3f px on %d images (fx %.1f px)", view, rms, len(dets), cam.K[0, 0]
    )
    info = {"rms_px": round(rms, 4), "n_images": len(dets), "dropped": sorted(dropped)}
    return cam, dets, info


# -- extrinsics -------------------------------------------------------------------------------
def _flip(det: _Detection) -> _Detection:
    """The same checkerboard detection with the corner order reversed (board turned 180 deg)."""
    return _Detection(det.stem, det.key, det.obj, det.img[::-1].copy(), det.ids)


def _stereo_pair(cam_a: Camera, cam_b: Camera, da: dict, db: dict, keys: list[str], checker: bool):
    """Pose of camera b relative to camera a from shared board images.

    Returns (R_ab (3, 3), t_ab (3,), rms, flipped keys of b, used keys); x_b = R_ab x_a + t_ab.
    """
    pairs = []
    for k in keys:
        a, b = da[k], db[k]
        if checker:
            pa = _pose(a, cam_a)
            cands = [(False, _pose(b, cam_b)), (True, _pose(b, cam_b, b.img[::-1]))]
            if pa is None:
                continue
            rel = []
            for fl, pb in cands:
                if pb is not None:
                    rel.append((fl, pb[0] @ pa[0].T))
            pairs.append((k, rel))
        else:
            pairs.append((k, [(False, None)]))
    flipped: set[str] = set()
    used = [k for k, _ in pairs]
    if checker and pairs:
        # The candidate relative rotation agreeing with most images is the reference.
        allc = [(k, fl, R) for k, rel in pairs for fl, R in rel]
        support = [
            sum(
                min((_rot_angle_deg(R @ R2.T) for _, R2 in rel), default=180) < 10
                for _, rel in pairs
            )
            for _, _, R in allc
        ]
        R_ref = allc[int(np.argmax(support))][2]
        used = []
        for k, rel in pairs:
            ang = [(_rot_angle_deg(R @ R_ref.T), fl) for fl, R in rel]
            best = min(ang, default=(180, False))
            if best[0] < 10:
                used.append(k)
                if best[1]:
                    flipped.add(k)
            else:
                log.info(
                    "%s-%s: board image %s disagrees with the others; not used for this pair",
                    cam_a.name,
                    cam_b.name,
                    k,
                )
    if not used:
        return None
    obj, ia, ib = [], [], []
    for k in used:
        a, b = da[k], (_flip(db[k]) if k in flipped else db[k])
        common, xa, xb = np.intersect1d(a.ids, b.ids, return_indices=True)
        if len(common) < 4:
            continue
        obj.append(a.obj[xa].astype(np.float32))
        ia.append(a.img[xa].astype(np.float32).reshape(-1, 1, 2))
        ib.append(b.img[xb].astype(np.float32).reshape(-1, 1, 2))
    if not obj:
        return None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-8)
    out = cv2.stereoCalibrate(
        obj,
        ia,
        ib,
        cam_a.K,
        cam_a.dist,
        cam_b.K,
        cam_b.dist,
        cam_a.image_size,
        flags=cv2.CALIB_FIX_INTRINSIC,
        criteria=crit,
    )
    rms, R, T = out[0], out[5], out[6]
    return np.asarray(R), np.asarray(T).ravel(), float(rms), flipped, used


def _place_cameras(views, cams, dets, sources, checker):
    """Initial world poses of all cameras (world = first camera) by chained stereo."""
    by_key = {v: {d.key: d for d in dets[v]} for v in views}
    placed = {views[0]: (np.eye(3), np.zeros(3))}
    order = [views[0]]
    while len(placed) < len(views):
        links = []
        for a in order:
            for b in views:
                if b in placed:
                    continue
                shared = sorted(set(by_key[a]) & set(by_key[b]))
                if shared:
                    links.append((a != views[0], -len(shared), order.index(a), a, b, shared))
        if not links:
            missing = [v for v in views if v not in placed]
            v = missing[0]
            raise Zf3dError(
                f"{sources[v]}: view {v!r} shares no usable board image (same file name, "
                f"same instant) with the views {order}; take board images seen by both "
                "cameras and name them alike"
            )
        *_, a, b, shared = min(links)
        res = _stereo_pair(cams[a], cams[b], by_key[a], by_key[b], shared, checker)
        if res is None:
            raise Zf3dError(
                f"{sources[b]}: view {b!r} and view {a!r} share {len(shared)} board images "
                "but none gives a consistent relative pose; check the image pairing"
            )
        R_ab, t_ab, rms, flipped, used = res
        for k in flipped:
            by_key[b][k] = _flip(by_key[b][k])
        Ra, ta = placed[a]
        placed[b] = (R_ab @ Ra, R_ab @ ta + t_ab)
        order.append(b)
        log.info(
            "%s placed from %s: stereoCalibrate RMS %.3f px on %d image pairs (baseline %.1f mm)",
            b,
            a,
            rms,
            len(used),
            np.linalg.norm(t_ab),
        )
    dets = {v: list(by_key[v].values()) for v in views}
    return placed, order, dets


def _bundle_adjust(views, cams, poses, order, dets, checker, refine_intrinsics=True, fix_k3=False):
    """Refine camera poses (first fixed), board poses and optionally all intrinsics jointly.

    Every board view enters: those shared between cameras tie the poses together, those
    seen by one camera only constrain its intrinsics. Parameters: per camera ``fx, fy,
    cx, cy`` and the distortion coefficients (when ``refine_intrinsics``), per camera
    but the first a Rodrigues vector and translation (mm), per board instant the same.
    Solved by ``scipy.optimize.least_squares`` (Huber loss, 1 px) with an analytic
    Jacobian: dense with exact steps up to ``MAX_DENSE_PARAMS`` unknowns, sparse with LSMR
    steps beyond. ``k3`` stays fixed when ``fix_k3``. ``cams`` are updated in place.

    Returns (poses, residual table: list of (view, key, squared errors (n,))).
    """
    # Board pose per instant from the first (in placement order) view that saw it.
    keys, board = [], {}
    for v in order:
        Rv, tv = poses[v]
        for d in dets[v]:
            if d.key in board:
                continue
            p = _pose(d, cams[v])
            if p is None:
                continue
            Rb, tb = p
            board[d.key] = (Rv.T @ Rb, Rv.T @ (tb - tv))
            keys.append(d.key)
    key_index = {k: j for j, k in enumerate(keys)}
    # Make every other view's checkerboard order agree with that board pose.
    obs = []
    for v in views:
        Rv, tv = poses[v]
        for d in dets[v]:
            if d.key not in board:
                continue
            if checker:
                Rb, tb = board[d.key]
                pred = _project(d.obj, cv2.Rodrigues(Rv @ Rb)[0], Rv @ tb + tv, cams[v])
                if _rms(pred, d.img[::-1]) < _rms(pred, d.img):
                    d = _flip(d)
            obs.append((views.index(v), key_index[d.key], d))

    # Parameter layout: [intrinsics of every camera] [poses of cameras 1..] [board poses].
    # Free intrinsics per camera: indices into (fx, fy, cx, cy, *dist); k3 (dist[4]) may
    # stay fixed.
    free = [
        np.array([i for i in range(4 + len(cams[v].dist)) if not (fix_k3 and i == 8)], int)
        if refine_intrinsics
        else np.zeros(0, int)
        for v in views
    ]
    n_int = [len(f) for f in free]
    int_off = np.r_[0, np.cumsum(n_int)].astype(int)
    cam_base = int(int_off[-1])
    n_cam, n_key = len(views) - 1, len(keys)
    board_base = cam_base + 6 * n_cam
    x0 = np.zeros(board_base + 6 * n_key)
    for i, v in enumerate(views):
        if refine_intrinsics:
            K = cams[v].K
            full = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], cams[v].dist]
            x0[int_off[i] : int_off[i + 1]] = full[free[i]]
    for i, v in enumerate(views[1:]):
        R, t = poses[v]
        x0[cam_base + 6 * i : cam_base + 6 * i + 6] = np.r_[cv2.Rodrigues(R)[0].ravel(), t]
    for j, k in enumerate(keys):
        R, t = board[k]
        x0[board_base + 6 * j : board_base + 6 * j + 6] = np.r_[cv2.Rodrigues(R)[0].ravel(), t]

    # Sparsity pattern: each observation's rows touch its camera's intrinsics, its camera
    # pose (not for the first camera) and its board pose.
    starts = np.r_[0, np.cumsum([2 * len(d.obj) for _, _, d in obs])].astype(int)
    n_res = int(starts[-1])
    rows_idx, cols_idx = [], []
    for (ci, kj, _), s, e in zip(obs, starts[:-1], starts[1:], strict=True):
        cols = np.r_[
            np.arange(int_off[ci], int_off[ci + 1]),
            np.arange(cam_base + 6 * (ci - 1), cam_base + 6 * ci) if ci > 0 else [],
            np.arange(board_base + 6 * kj, board_base + 6 * kj + 6),
        ].astype(int)
        rr, cc = np.meshgrid(np.arange(s, e), cols, indexing="ij")
        rows_idx.append(rr.ravel())
        cols_idx.append(cc.ravel())
    rows_idx, cols_idx = np.concatenate(rows_idx), np.concatenate(cols_idx)

    # Small problems: dense Jacobian and exact trust-region steps (converge in a few
    # iterations); large ones: sparse Jacobian and LSMR steps.
    dense = len(x0) <= MAX_DENSE_PARAMS

    def intrinsics(x, ci):
        if not refine_intrinsics:
            return cams[views[ci]].K, cams[views[ci]].dist
        K0 = cams[views[ci]].K
        p = np.r_[K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2], cams[views[ci]].dist]
        p[free[ci]] = x[int_off[ci] : int_off[ci + 1]]
        K = np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
        return K, p[4:]

    def evaluate(x, want_jac: bool):
        out = np.empty(n_res)
        vals = []
        for (ci, kj, d), s in zip(obs, starts[:-1], strict=True):
            bo = board_base + 6 * kj
            co = cam_base + 6 * (ci - 1)
            rc, tc = (np.zeros(3), np.zeros(3)) if ci == 0 else (x[co : co + 3], x[co + 3 : co + 6])
            # Board-to-camera pose: R = Rc Rb, t = Rc tb + tc.
            r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(
                x[bo : bo + 3], x[bo + 3 : bo + 6], rc, tc
            )
            K, dist = intrinsics(x, ci)
            px, J = cv2.projectPoints(d.obj, r3, t3, K, dist)
            e = s + 2 * len(d.obj)
            out[s:e] = (px.reshape(-1, 2) - d.img).ravel()
            if want_jac:
                Jr, Jt = J[:, 0:3], J[:, 3:6]
                parts = []
                if refine_intrinsics:
                    parts.append(J[:, 6 + free[ci]])  # fx, fy, cx, cy, dist
                if ci > 0:
                    parts += [Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2]
                parts += [Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1]
                vals.append(np.hstack(parts).ravel())
        if not want_jac:
            return out, None
        jac = sparse.csr_matrix((np.concatenate(vals), (rows_idx, cols_idx)), shape=(n_res, len(x)))
        if dense:
            jac = jac.toarray()
        return out, jac

    def residuals(x):
        return evaluate(x, False)[0]

    def jacobian(x):
        return evaluate(x, True)[1]

    r0 = residuals(x0)
    sol = least_squares(
        residuals,
        x0,
        jac=jacobian,
        loss="huber",
        f_scale=1.0,
        x_scale="jac",
        method="trf",
        tr_solver="exact" if dense else "lsmr",
        xtol=1e-10,
        ftol=1e-10,
        max_nfev=200,
    )
    r = sol.fun
    log.info(
        "bundle adjustment (%s): RMS %.3f -> %.3f px over %d board views, %d parameters "
        "(%d evaluations, %s)",
        "poses and intrinsics" if refine_intrinsics else "poses",
        np.sqrt(np.mean(r0**2) * 2),
        np.sqrt(np.mean(r**2) * 2),
        len(obs),
        len(x0),
        sol.nfev,
        sol.message,
    )
    if refine_intrinsics:
        for i, v in enumerate(views):
            K, dist = intrinsics(sol.x, i)
            cams[v].K, cams[v].dist = K, dist.copy()
    new = {views[0]: (np.eye(3), np.zeros(3))}
    for i, v in enumerate(views[1:]):
        o = cam_base + 6 * i
        new[v] = (cv2.Rodrigues(sol.x[o : o + 3])[0], sol.x[o + 3 : o + 6].copy())
    table = [
        (views[ci], keys[kj], np.sum(r[s:e].reshape(-1, 2) ** 2, axis=1))
        for (ci, kj, _), s, e in zip(obs, starts[:-1], starts[1:], strict=True)
    ]
    return new, table


def _stereo_report(views, table) -> tuple[dict, dict]:
    """Per-camera and per-pair RMS (px) from bundle-adjustment residuals."""
    per_cam = {}
    for v in views:
        sq = [e for vv, _, e in table if vv == v]
        per_cam[v] = round(float(np.sqrt(np.mean(np.concatenate(sq)))), 4) if sq else None
    pairs = {}
    by = {v: {k: e for vv, k, e in table if vv == v} for v in views}
    for i, a in enumerate(views):
        for b in views[i + 1 :]:
            shared = sorted(set(by[a]) & set(by[b]))
            if not shared:
                continue
            sq = np.concatenate([by[a][k] for k in shared] + [by[b][k] for k in shared])
            pairs[f"{a}-{b}"] = {
                "rms_px": round(float(np.sqrt(np.mean(sq))), 4),
                "n_pairs": len(shared),
            }
    total = np.concatenate([e for _, _, e in table])
    return {"rms_px": round(float(np.sqrt(np.mean(total))), 4), "pairs": pairs}, per_cam


# -- main entry -----------------------------------------------------------------------------
def calibrate(exp, params: dict | None = None) -> CalibrationResult:
    """Calibrate the cameras of an experiment from its board images.

    Parameters
    ----------
    exp : zf3d.io.experiment.Experiment
        The experiment; board images come from ``exp.calib_source(view)``, the board from
        ``exp.board()``.
    params : dict
        The ``calibrate`` section of the workflow config: ``max_image_rms_px`` (px,
        default 1.0), ``max_images`` (per view, default 40), ``fix_k3`` (default True),
        ``refine_intrinsics`` (in the bundle adjustment, default True) and ``distortion``
        (``standard``: k1 k2 p1 p2 k3; ``rational``: also k4 k5 k6, for wide-angle lenses).

    Returns
    -------
    CalibrationResult
        Cameras in the first view's camera frame (mm), quality figures and a per-image table.

    Raises
    ------
    Zf3dError
        Missing board images, no board found, mixed image sizes, fewer than 3 usable
        images in a view, or a view sharing no board image with the others.
    """
    params = {**DEFAULTS, **(params or {})}
    max_images = int(params["max_images"])
    max_rms = float(params["max_image_rms_px"])
    if params["distortion"] not in DISTORTION_MODELS:
        raise Zf3dError(
            f"calibrate.distortion = {params['distortion']!r}: use one of "
            f"{', '.join(DISTORTION_MODELS)}"
        )
    rational = params["distortion"] == "rational"
    fix_k3 = bool(params["fix_k3"]) and not rational  # the rational model needs k3
    flags = cv2.CALIB_RATIONAL_MODEL if rational else (cv2.CALIB_FIX_K3 if fix_k3 else 0)
    board = exp.board()
    kind = _board_type(board)
    checker = kind == "checkerboard"
    obj_all = board_object_points(board)
    views = list(exp.views)

    rows: list[dict] = []
    cams, dets, infos, sources, corners = {}, {}, {}, {}, {}
    for view in views:
        source = exp.calib_source(view)
        if source is None:
            raise Zf3dError(
                f"{exp.root / 'calib'}: no board images for view {view!r}; expected "
                f"calib/{view}/*.png or calib/{view}{VIDEO_EXTS[0]}"
            )
        sources[view] = source
        found, size, n_tried = [], None, 0
        for stem, img in _read_images(source, max_images):
            n_tried += 1
            size = (img.shape[1], img.shape[0])
            res = detect_board(img, board, return_ids=True)
            if res is None:
                rows.append(
                    dict(view=view, image=stem, rms_px=np.nan, used=False, reason="no board found")
                )
                continue
            pts, ids = res
            found.append(_Detection(stem, _instant_key(stem, view), obj_all[ids], pts, ids))
            rows.append(dict(view=view, image=stem, rms_px=np.nan, used=False, reason=""))
        log.info("%s: board found in %d of %d images", view, len(found), n_tried)
        if not found:
            raise Zf3dError(
                f"{source}: no {board['cols']}x{board['rows']} {kind} board found in any of "
                f"the {n_tried} images; check board cols/rows (inner corners) in "
                "experiment.yaml"
            )
        if len(found) < MIN_IMAGES:
            raise Zf3dError(
                f"{source}: board found in only {len(found)} of {n_tried} images (need "
                f"{MIN_IMAGES}); add board images or check the board spec in experiment.yaml"
            )
        corners[view] = np.concatenate([d.img for d in found])
        cams[view], dets[view], infos[view] = _calibrate_intrinsics(
            view, found, size, max_rms, rows, flags
        )

    extra: dict = {"cameras": infos, "board": dict(board)}
    if len(views) >= 2:
        poses, order, dets = _place_cameras(views, cams, dets, sources, checker)
        poses, table = _bundle_adjust(
            views,
            cams,
            poses,
            order,
            dets,
            checker,
            # The rational model's numerator and denominator trade off freely: refining
            # its intrinsics jointly diverged (fx 900 -> 829 px on the synthetic set), so
            # it keeps the per-camera intrinsics and the poses alone are refined.
            refine_intrinsics=bool(params["refine_intrinsics"]) and not rational,
            fix_k3=fix_k3,
        )
        for v in views:
            cams[v].R, cams[v].t = poses[v]
        stereo, per_cam = _stereo_report(views, table)
        for v in views:
            infos[v]["stereo_rms_px"] = per_cam[v]
        extra["stereo"] = stereo
        log.info("stereo RMS %.3f px; pairs %s", stereo["rms_px"], stereo["pairs"])
    group = CameraGroup([cams[v] for v in views], world=f"camera:{views[0]}")
    per_image = pd.DataFrame(rows, columns=["view", "image", "rms_px", "used", "reason"])
    per_image["used"] = per_image["used"].astype(bool)
    return CalibrationResult(group=group, extra=extra, per_image=per_image, corners=corners)


# -- QC ---------------------------------------------------------------------------------------
def qc_figure(result: CalibrationResult, path) -> None:
    """Write a PNG with, per camera, per-image RMS bars and corner coverage.

    Parameters
    ----------
    result : CalibrationResult
        Output of :func:`calibrate`.
    path : str or Path
        PNG to write (parent folders are created).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = result.group.names
    fig, axes = plt.subplots(
        len(views),
        2,
        figsize=(11, 3.4 * len(views)),
        squeeze=False,
        gridspec_kw={"width_ratios": [1.6, 1]},
    )
    df = result.per_image
    for row, view in zip(axes, views, strict=True):
        ax = row[0]
        d = df[df["view"] == view].reset_index(drop=True)
        x = np.arange(len(d))
        rms = d["rms_px"].to_numpy(dtype=float)
        used = d["used"].to_numpy(dtype=bool)
        dropped = ~used & np.isfinite(rms)
        ax.bar(x[used], rms[used], color="tab:blue", label="used")
        if dropped.any():
            ax.bar(x[dropped], rms[dropped], color="tab:red", hatch="//", label="dropped")
        none = ~np.isfinite(rms)
        if none.any():
            ax.plot(x[none], np.zeros(none.sum()), "kx", label="no board")
        info = result.extra.get("cameras", {}).get(view, {})
        ax.set_title(
            f"{view}: per-image RMS (camera RMS {info.get('rms_px', float('nan'))} px, "
            f"{info.get('n_images', '?')} images)",
            fontsize=9,
        )
        ax.set_ylabel("RMS, px")
        ax.set_xticks(x)
        ax.set_xticklabels(d["image"], rotation=90, fontsize=6)
        ax.legend(fontsize=7)
        ax = row[1]
        w, h = result.group[view].image_size
        pts = result.corners.get(view, np.zeros((0, 2)))
        ax.add_patch(plt.Rectangle((0, 0), w, h, fill=False, color="k"))
        ax.scatter(pts[:, 0], pts[:, 1], s=2, alpha=0.5)
        ax.set_xlim(-0.02 * w, 1.02 * w)
        ax.set_ylim(1.02 * h, -0.02 * h)
        ax.set_aspect("equal")
        ax.set_title(f"{view}: corner coverage ({len(pts)} corners)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


# -- comparison -------------------------------------------------------------------------------
COMPARE_COLUMNS = [
    "camera",
    "dfx_px",
    "dfy_px",
    "dcx_px",
    "dcy_px",
    "dfx_pct",
    "dfy_pct",
    "dcx_pct",
    "dcy_pct",
    "ddist_max",
    "rot_deg",
    "center_mm",
]


def _relative_poses(group: CameraGroup) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each camera's (R, centre) in the frame of the group's first camera (mm)."""
    R0, t0 = group.cameras[0].R, group.cameras[0].t
    out = {}
    for c in group.cameras:
        R = c.R @ R0.T  # first-camera frame -> camera c
        t = c.t - R @ t0
        out[c.name] = (R, -R.T @ t)
    return out


def compare(a: CameraGroup, b: CameraGroup) -> pd.DataFrame:
    """Intrinsics and relative-pose differences between two calibrations of the same rig.

    Both groups are first expressed relative to their own first camera, so calibrations in
    different world frames compare; their first cameras must be the same view for the pose
    columns to be meaningful (the first camera itself then shows 0).

    Parameters
    ----------
    a, b : CameraGroup
        Two calibrations; cameras are matched by name (those in only one are left out).

    Returns
    -------
    pandas.DataFrame
        One row per shared camera, in ``a``'s order: ``camera``; ``dfx_px``, ``dfy_px``,
        ``dcx_px``, ``dcy_px`` (``b - a``, px) and the same in % of ``a``'s value
        (``dfx_pct``, ...); ``ddist_max`` (largest absolute difference of the distortion
        coefficients, the shorter vector padded with zeros); ``rot_deg`` (angle of the
        rotation between the two relative orientations, deg); ``center_mm`` (distance
        between the two relative optical centres, mm).

    Raises
    ------
    Zf3dError
        When the groups share no camera name.
    """
    shared = [n for n in a.names if n in b.names]
    if not shared:
        raise Zf3dError(
            f"compare: the calibrations share no camera name ({a.names} vs {b.names}); "
            "name the views alike"
        )
    if a.names[0] != b.names[0]:
        log.warning(
            "compare: first cameras differ (%s vs %s); relative poses are not comparable",
            a.names[0],
            b.names[0],
        )
    pa, pb = _relative_poses(a), _relative_poses(b)
    rows = []
    for name in shared:
        ca, cb = a[name], b[name]
        ia = np.array([ca.K[0, 0], ca.K[1, 1], ca.K[0, 2], ca.K[1, 2]])
        ib = np.array([cb.K[0, 0], cb.K[1, 1], cb.K[0, 2], cb.K[1, 2]])
        diff = ib - ia
        pct = 100.0 * diff / np.where(np.abs(ia) > 0, ia, np.nan)
        n = max(len(ca.dist), len(cb.dist))
        da = np.pad(ca.dist, (0, n - len(ca.dist)))
        db = np.pad(cb.dist, (0, n - len(cb.dist)))
        (Ra, Ca), (Rb, Cb) = pa[name], pb[name]
        rows.append(
            [
                name,
                *diff.tolist(),
                *pct.tolist(),
                float(np.max(np.abs(db - da))) if n else 0.0,
                _rot_angle_deg(Rb @ Ra.T),
                float(np.linalg.norm(Cb - Ca)),
            ]
        )
    return pd.DataFrame(rows, columns=COMPARE_COLUMNS)

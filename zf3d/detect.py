"""Fish detection: median background, foreground mask, blobs with PCA ellipses.

Coordinates are image pixels: ``x`` along columns, ``y`` along rows (pointing down), pixel
``(row, col)`` has its centre at ``(x, y) = (col, row)``. Angles are in degrees in the same
frame (positive from +x towards +y), matching :func:`cv2.ellipse`.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pandas as pd
from scipy import ndimage

from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

BLOB_COLUMNS = [
    "label",
    "x",
    "y",
    "area",
    "major",
    "minor",
    "angle",
    "skew",
    "bend",
    "x0",
    "y0",
    "x1",
    "y1",
]
SPLIT_LEVELS = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0)  # threshold multipliers tried on a merged blob
MEDIAN_BLOCK_ROWS = 8  # rows per block of the background median (fastest of 8 / 32 / 128)
# arena 'auto' (find_round_arena): radius bounds as fractions of the image sides, the
# Hough transform's circularity threshold (0..1, 1 = perfect circle), the outward slack as
# a fraction of the radius, and the vertices of the resulting polygon
ARENA_MIN_RADIUS = 0.25
ARENA_MAX_RADIUS = 0.6
ARENA_CIRCULARITY = 0.8
ARENA_SLACK = 0.01
ARENA_POINTS = 360


class BlobTable:
    """One frame's blobs: columns of equal length, read like a DataFrame's.

    ``len(table)`` is the number of blobs, ``table["x"]`` a column (an ndarray),
    ``"skew" in table`` tests for a column, :meth:`to_frame` gives a DataFrame. The tracker
    builds one per frame; a DataFrame costs about 1 ms to build and 0.1 ms per column read,
    as much as the particle weighting of a fish. Code that reads blob tables reads
    columns with ``np.asarray(table[name])``, so a DataFrame with the same columns (e.g.
    external detections) works too.

    Parameters
    ----------
    columns : dict of str to array_like, shape (k,) each
    """

    __slots__ = ("columns", "_n")

    def __init__(self, columns: dict) -> None:
        self.columns = {str(k): np.asarray(v) for k, v in columns.items()}
        lengths = {len(v) for v in self.columns.values()}
        if len(lengths) > 1:
            raise Zf3dError(f"BlobTable: columns differ in length: {sorted(lengths)}")
        self._n = lengths.pop() if lengths else 0

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __contains__(self, name: object) -> bool:
        return name in self.columns

    def replace(self, **columns) -> BlobTable:
        """A copy with some columns replaced (scalars are broadcast to every row)."""
        new = {k: np.broadcast_to(v, (self._n,)).copy() for k, v in columns.items()}
        return BlobTable({**self.columns, **new})

    def to_frame(self) -> pd.DataFrame:
        """The table as a DataFrame (columns in order)."""
        return pd.DataFrame(self.columns)


def _check_stack(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.shape[0] < 1:
        raise Zf3dError(
            f"frames: expected a stack of grey images (n, height, width), got shape {frames.shape}"
        )
    return frames


def estimate_background(frames: np.ndarray) -> np.ndarray:
    """Per-pixel median of sampled frames.

    Parameters
    ----------
    frames : ndarray, shape (n, h, w), uint8
        Frames sampled over the video (e.g. evenly spaced). A fish that rests is removed
        as long as it is elsewhere in more than half of the samples.

    Returns
    -------
    ndarray, shape (h, w), float32
        Background grey level.
    """
    frames = _check_stack(frames)
    if frames.dtype != np.uint8:
        return np.median(frames, axis=0).astype(np.float32)
    # np.median sorts 60 values per pixel (1.4 s at 1280 x 1024); for 8-bit frames the two
    # middle order statistics come exactly from 8 counting passes each (0.3 s)
    n = frames.shape[0]
    out = np.empty(frames.shape[1:], dtype=np.float32)
    for r0 in range(0, frames.shape[1], MEDIAN_BLOCK_ROWS):  # row blocks stay in cache
        block = frames[:, r0 : r0 + MEDIAN_BLOCK_ROWS]
        lo, hi = (kth_smallest_uint8(block, k) for k in ((n - 1) // 2, n // 2))
        out[r0 : r0 + MEDIAN_BLOCK_ROWS] = (lo.astype(np.float32) + hi) / 2
    return out


def kth_smallest_uint8(frames: np.ndarray, k: int) -> np.ndarray:
    """The ``k``-th smallest value (0-based) of every pixel over a stack of 8-bit frames.

    Bit by bit from the top: the answer has bit ``b`` set when at most ``k`` values lie
    below the answer's higher bits with ``b`` set. Exact, and fast because it only counts.

    Parameters
    ----------
    frames : ndarray, shape (n, h, w), uint8
    k : int
        ``0 <= k < n``.

    Returns
    -------
    ndarray, shape (h, w), uint8
    """
    n = frames.shape[0]
    if not 0 <= k < n:
        raise Zf3dError(f"kth_smallest_uint8: need 0 <= k < n, got k={k}, n={n}")
    count = np.uint8 if n <= 255 else np.int64  # 8-bit counts are the fast case
    value = np.zeros(frames.shape[1:], dtype=np.uint8)
    for bit in range(7, -1, -1):
        cand = value | np.uint8(1 << bit)
        below = (frames < cand).sum(axis=0, dtype=count)
        np.copyto(value, cand, where=below <= k)
    return value


def polarity(frames: np.ndarray, background: np.ndarray) -> str:
    """Whether the fish are darker or brighter than the background.

    Noise is symmetric around the background while fish sit on one side: compare the
    extreme (99.9th percentile) negative and positive deviations.

    Parameters
    ----------
    frames : ndarray, shape (n, h, w) or (h, w), uint8
    background : ndarray, shape (h, w)

    Returns
    -------
    str
        ``"dark"`` or ``"bright"``.
    """
    frames = np.asarray(frames)
    if frames.ndim == 2:
        frames = frames[None]
    frames = _check_stack(frames)
    background = np.asarray(background, dtype=np.float32)
    if frames.shape[1:] != background.shape:
        raise Zf3dError(
            f"background shape {background.shape} differs from the frames' {frames.shape[1:]}"
        )
    # every 4th pixel of every 4th row: the extremes of a million deviations are as clear
    diff = frames[:, ::4, ::4].astype(np.float32) - background[None, ::4, ::4]
    bright = float(np.percentile(diff, 99.9))
    dark = float(np.percentile(-diff, 99.9))
    return "dark" if dark >= bright else "bright"


def find_round_arena(background: np.ndarray) -> tuple[float, float, float] | None:
    """The wall of a round arena in a background image.

    OpenCV's gradient Hough transform (``HOUGH_GRADIENT_ALT``, which scores how complete
    and circular each edge curve is) on the lightly blurred background, for circles of a
    radius between :data:`ARENA_MIN_RADIUS` x the shorter and :data:`ARENA_MAX_RADIUS` x
    the longer image side; the largest one found.

    Parameters
    ----------
    background : ndarray, shape (h, w)
        Background image (any numeric type; rounded to uint8).

    Returns
    -------
    (x, y, r) : tuple of float, or None
        Centre and radius, px; None when the image shows no such circle (a rectangular
        tank, or the wall out of view).
    """
    bg = np.clip(np.rint(np.asarray(background, dtype=np.float64)), 0, 255).astype(np.uint8)
    if bg.ndim != 2:
        raise Zf3dError(f"find_round_arena: expected a (h, w) image, got shape {bg.shape}")
    h, w = bg.shape
    circles = cv2.HoughCircles(
        cv2.GaussianBlur(bg, (0, 0), 2.0),
        cv2.HOUGH_GRADIENT_ALT,
        dp=1.5,
        minDist=min(h, w) / 4,
        param1=60,  # Canny's upper threshold, grey levels per pixel
        param2=ARENA_CIRCULARITY,
        minRadius=int(ARENA_MIN_RADIUS * min(h, w)),
        maxRadius=int(ARENA_MAX_RADIUS * max(h, w)),
    )
    if circles is None:
        return None
    x, y, r = max(circles[0], key=lambda c: c[2])
    return float(x), float(y), float(r)


def arena_polygon(background: np.ndarray, where: str = "background") -> np.ndarray:
    """The outline of the round arena of a background image, as a polygon for
    :meth:`zf3d.io.video.FrameSource.masked`.

    The circle of :func:`find_round_arena`, widened by :data:`ARENA_SLACK` of its radius
    so that the whole wall (and a fish touching it) lies inside, cut to the image.

    Parameters
    ----------
    background : ndarray, shape (h, w)
    where : str
        Names the image in the error message (a view, an experiment).

    Returns
    -------
    ndarray, shape (ARENA_POINTS, 2)
        ``(x, y)`` vertices, px.

    Raises
    ------
    Zf3dError
        No round arena in the image.
    """
    found = find_round_arena(background)
    if found is None:
        raise Zf3dError(
            f"{where}: arena 'auto' found no round arena wall in the background; give the "
            "tank's outline as a polygon instead, arena: {VIEW: [[x, y], ...]}"
        )
    x, y, r = found
    log.info("%s: round arena wall at (%.1f, %.1f) px, radius %.1f px", where, x, y, r)
    h, w = np.shape(background)
    t = np.linspace(0.0, 2.0 * np.pi, ARENA_POINTS, endpoint=False)
    rr = r * (1.0 + ARENA_SLACK)
    poly = np.stack([x + rr * np.cos(t), y + rr * np.sin(t)], axis=1)
    return np.clip(poly, 0.0, [w, h])


def foreground_mask(
    frame: np.ndarray,
    background: np.ndarray,
    threshold: float,
    polarity: str,
    open_size: int = 2,
) -> np.ndarray:
    """Pixels that differ from the background by more than ``threshold`` on the fish side.

    Parameters
    ----------
    frame : ndarray, shape (h, w), uint8
    background : ndarray, shape (h, w), float
    threshold : float
        Grey levels.
    polarity : {"dark", "bright"}
    open_size : int
        Side of the square opening kernel, px (1 disables). The default 2 removes single-pixel
        speckle and keeps thin (3 px) tails; a 3 x 3 closing then fills pinholes.

    Returns
    -------
    ndarray, shape (h, w), bool
    """
    frame = np.asarray(frame)
    if frame.ndim != 2:
        raise Zf3dError(f"frame: expected a grey image (height, width), got shape {frame.shape}")
    if frame.shape != np.shape(background):
        raise Zf3dError(
            f"frame shape {frame.shape} differs from the background's {np.shape(background)}"
        )
    if polarity not in ("dark", "bright"):
        raise Zf3dError(f"polarity {polarity!r}: expected 'dark' or 'bright'")
    return mask_from_contrast(contrast(frame, background, polarity), threshold, open_size)


def mask_from_contrast(diff: np.ndarray, threshold: float, open_size: int = 2) -> np.ndarray:
    """The foreground mask of :func:`foreground_mask` from a precomputed :func:`contrast`.

    The morphology runs on the bands of rows that hold foreground (:func:`row_bands`, with
    a margin wider than the kernels reach), not on the whole frame: the result is the same
    and fish fill a quarter of the rows or less.
    """
    # cv2.threshold on uint8 is several times faster than numpy's comparison + cast
    if diff.dtype == np.uint8 and threshold >= 0:
        raw = cv2.threshold(diff, min(float(np.floor(threshold)), 255.0), 1, cv2.THRESH_BINARY)[1]
    else:
        raw = (diff > threshold).astype(np.uint8)
    mask = np.zeros_like(raw)
    k = np.ones((open_size, open_size), np.uint8)
    close = np.ones((3, 3), np.uint8)
    # rows the opening (open_size - 1 each way) and the closing (2 each way) can reach
    for r0, r1 in row_bands(raw, margin=open_size + 3):
        band = raw[r0:r1]
        if open_size > 1:
            # erode and dilate with opposite anchors so that even-sized kernels do not shift
            band = cv2.erode(band, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
            band = cv2.dilate(band, k, anchor=(open_size - 1, open_size - 1))
        mask[r0:r1] = cv2.morphologyEx(band, cv2.MORPH_CLOSE, close)
    return mask.view(bool)


def row_bands(mask: np.ndarray, margin: int) -> list[tuple[int, int]]:
    """Bands of rows that hold the nonzero pixels of a mask, each widened by ``margin`` rows.

    Bands that would overlap or touch are merged, so every band begins and ends with at
    least ``margin`` rows without nonzero pixels (except at the image border) and no
    nonzero pixel lies outside the bands; band starts are even (OpenCV's connected
    components scan rows in pairs, so labelling band by band numbers blobs as on the whole
    image).

    Parameters
    ----------
    mask : ndarray, shape (h, w), uint8
    margin : int
        Rows added above and below each run of nonzero rows (clipped to the image).

    Returns
    -------
    list of (start, stop)
        Row ranges, top to bottom, stop exclusive.
    """
    h = mask.shape[0]
    # a row sum by cv2.reduce: 0.03 ms at 1280 x 1024 (its REDUCE_MAX: 1.7 ms)
    rows = np.flatnonzero(cv2.reduce(mask, 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).ravel())
    if not rows.size:
        return []
    starts = np.maximum(rows - margin, 0) // 2 * 2
    stops = np.minimum(rows + margin + 1, h)
    # a new band where a row's start lies past the end of everything before it
    new = np.r_[True, starts[1:] > np.maximum.accumulate(stops)[:-1]]
    first = np.flatnonzero(new)
    ends = np.maximum.reduceat(stops, first)
    return list(zip(starts[first].tolist(), ends.tolist(), strict=True))


def contrast(frame: np.ndarray, background: np.ndarray, polarity: str) -> np.ndarray:
    """Grey-level difference to the background on the fish side, clipped at 0.

    Parameters
    ----------
    frame : ndarray, shape (h, w), uint8
    background : ndarray, shape (h, w), uint8 or float
        A float background is rounded to grey levels (pass a uint8 one to save that work
        on every frame).
    polarity : {"dark", "bright"}

    Returns
    -------
    ndarray, shape (h, w), uint8
        ``background - frame`` for dark fish, ``frame - background`` for bright fish,
        saturated to 0..255 (only the fish side matters).
    """
    frame = np.asarray(frame, dtype=np.uint8)
    bg = np.asarray(background)
    if bg.dtype != np.uint8:
        bg = np.clip(np.rint(bg), 0, 255).astype(np.uint8)
    return cv2.subtract(bg, frame) if polarity == "dark" else cv2.subtract(frame, bg)


def ellipse_from_moments(
    n: np.ndarray,
    sx: np.ndarray,
    sy: np.ndarray,
    sxx: np.ndarray,
    sxy: np.ndarray,
    syy: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """PCA ellipses from raw pixel moments (vectorised over blobs).

    Parameters
    ----------
    n, sx, sy, sxx, sxy, syy : ndarray, shape (k,)
        Pixel count and sums of x, y, x^2, xy, y^2 per blob.

    Returns
    -------
    cx, cy, major, minor, angle : ndarray, shape (k,)
        Centroid (px), full axis lengths ``4 sqrt(eigenvalue)`` (px) and the major axis
        angle in (-90, 90] deg.
    """
    n = np.maximum(np.asarray(n, dtype=np.float64), 1.0)
    cx, cy = sx / n, sy / n
    vxx = np.maximum(sxx / n - cx * cx, 0.0)
    vyy = np.maximum(syy / n - cy * cy, 0.0)
    vxy = sxy / n - cx * cy
    half_tr = 0.5 * (vxx + vyy)
    disc = np.sqrt((0.5 * (vxx - vyy)) ** 2 + vxy**2)
    l1 = half_tr + disc
    l2 = np.maximum(half_tr - disc, 0.0)
    angle = np.degrees(0.5 * np.arctan2(2.0 * vxy, vxx - vyy))
    angle = np.where(angle <= -90.0, angle + 180.0, angle)
    return cx, cy, 4.0 * np.sqrt(l1), 4.0 * np.sqrt(l2), angle


def ellipse_pca(xs: np.ndarray, ys: np.ndarray) -> tuple[float, float, float, float, float]:
    """Ellipse of a set of pixels by principal component analysis.

    Parameters
    ----------
    xs, ys : ndarray, shape (m,)
        Pixel coordinates, px.

    Returns
    -------
    cx, cy : float
        Centroid, px.
    major, minor : float
        FULL axis lengths, px: ``4 sqrt(eigenvalue)`` (a uniform ellipse with semi-axis
        ``s`` has variance ``s^2 / 4`` along that axis).
    angle : float
        Direction of the major axis, deg, in (-90, 90].
    """
    xs = np.asarray(xs, dtype=np.float64).ravel()
    ys = np.asarray(ys, dtype=np.float64).ravel()
    if xs.size == 0 or xs.size != ys.size:
        raise Zf3dError(f"ellipse_pca: need equal, non-empty xs and ys (got {xs.size}, {ys.size})")
    # centre first for numerical accuracy
    x0, y0 = xs.mean(), ys.mean()
    dx, dy = xs - x0, ys - y0
    out = ellipse_from_moments(
        np.array([xs.size]),
        np.array([dx.sum()]),
        np.array([dy.sum()]),
        np.array([(dx * dx).sum()]),
        np.array([(dx * dy).sum()]),
        np.array([(dy * dy).sum()]),
    )
    cx, cy, major, minor, angle = (float(v[0]) for v in out)
    return cx + x0, cy + y0, major, minor, angle


def find_blobs(mask: np.ndarray, min_area: int) -> tuple[np.ndarray, BlobTable]:
    """Connected components of a foreground mask with their PCA ellipses.

    Parameters
    ----------
    mask : ndarray, shape (h, w), bool
    min_area : int
        Components with fewer pixels are dropped (noise), px.

    Returns
    -------
    labels : ndarray, shape (h, w), int32
        0 = background, 1..k = kept blobs (renumbered contiguously).
    blobs : BlobTable
        One row per kept blob, in label order: ``label, x, y`` (centroid, px), ``area`` (px),
        ``major, minor`` (full axes, px), ``angle`` (deg, (-90, 90]), ``skew`` and ``bend``
        (head / tail asymmetry and body bend along ``angle``, dimensionless and rad; see
        :func:`_shape_moments`), bounding box ``x0, y0, x1, y1`` (px, end exclusive).
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise Zf3dError(f"mask: expected (height, width), got shape {mask.shape}")
    mask8 = np.ascontiguousarray(mask.view(np.uint8) if mask.dtype == bool else mask, np.uint8)
    # label band by band (the blobs fill a quarter of the rows or less), numbering on
    lab = np.zeros(mask.shape, dtype=np.int32)
    n_lab = 1
    for r0, r1 in row_bands(mask8, margin=1):
        n_b, lab_b = cv2.connectedComponents(mask8[r0:r1], connectivity=8, ltype=cv2.CV_32S)
        if n_lab > 1:
            lab_b[lab_b > 0] += n_lab - 1
        lab[r0:r1] = lab_b
        n_lab += n_b - 1
    # Everything below works on the foreground pixels only (a small share of the image):
    # cv2.findNonZero lists them far faster than a full-image scan.
    nz = cv2.findNonZero(mask8)
    if nz is None:
        return lab, _empty_blobs()
    nz = nz.reshape(-1, 2)  # (N, 1, 2) or (N, 2) depending on the OpenCV version
    xs, ys = nz[:, 0], nz[:, 1]
    lv = lab[ys, xs]
    area = np.bincount(lv, minlength=n_lab)
    keep = area >= max(int(min_area), 1)
    keep[0] = False
    k = int(keep.sum())
    remap = np.zeros(n_lab, dtype=np.int32)
    remap[keep] = np.arange(1, k + 1, dtype=np.int32)
    if k < n_lab - 1:  # drop the noise components, renumber the others 1..k
        lv = remap[lv]
        lab[ys, xs] = lv
    if k == 0:
        return lab, _empty_blobs()
    return lab, _blob_rows(xs, ys, lv, k)


def _empty_blobs() -> BlobTable:
    ints = {"label": np.int32, "area": np.int64, "x0": np.int64, "y0": np.int64}
    ints |= {"x1": np.int64, "y1": np.int64}
    return BlobTable({c: np.zeros(0, dtype=ints.get(c, np.float64)) for c in BLOB_COLUMNS})


def _blob_rows(xs: np.ndarray, ys: np.ndarray, lv: np.ndarray, k: int) -> BlobTable:
    """Blob table from the foreground pixels ``(xs, ys)`` and their labels ``lv`` (0..k)."""
    on = lv > 0
    xs, ys, lv = xs[on].astype(np.int64), ys[on].astype(np.int64), lv[on]
    m = k + 1
    cnt = np.bincount(lv, minlength=m)[1:]
    # moments about each blob's bounding-box corner, for numerical accuracy
    lo_x = np.full(m, np.iinfo(np.int64).max)
    lo_y = lo_x.copy()
    hi_x = np.full(m, -1, dtype=np.int64)
    hi_y = hi_x.copy()
    np.minimum.at(lo_x, lv, xs)
    np.minimum.at(lo_y, lv, ys)
    np.maximum.at(hi_x, lv, xs)
    np.maximum.at(hi_y, lv, ys)
    dx = (xs - lo_x[lv]).astype(np.float64)
    dy = (ys - lo_y[lv]).astype(np.float64)

    def bc(w):
        return np.bincount(lv, weights=w, minlength=m)[1:]

    cx, cy, major, minor, angle = ellipse_from_moments(
        cnt, bc(dx), bc(dy), bc(dx * dx), bc(dx * dy), bc(dy * dy)
    )
    skew, bend = _shape_moments(dx, dy, lv, cx, cy, angle, major, m)
    return BlobTable(
        {
            "label": np.arange(1, k + 1, dtype=np.int32),
            "x": cx + lo_x[1:],
            "y": cy + lo_y[1:],
            "area": cnt.astype(np.int64),
            "major": major,
            "minor": minor,
            "angle": angle,
            "skew": skew,
            "bend": bend,
            "x0": lo_x[1:],
            "y0": lo_y[1:],
            "x1": hi_x[1:] + 1,
            "y1": hi_y[1:] + 1,
        }
    )


def _shape_moments(dx, dy, lv, cx, cy, angle, major, m):
    """Head / tail asymmetry and bend of each blob, in its own axis frame.

    ``u`` runs along ``angle``, ``v`` at ``angle + 90`` deg. ``skew`` is the third
    standardised moment of ``u``: a fish's mass sits at its thick head end, so the long
    tail of the distribution, and a positive skew, points at the tail. ``bend`` is the
    fitted curvature ``c`` of ``v = c (u^2 - <u^2>)`` times twice the major axis, about the
    angle (rad) that a body bent along a circular arc spans: both body ends lie on the
    ``+v`` side for ``bend > 0``. Both are 0 for blobs of fewer than 6 pixels.
    """
    t = np.radians(angle)
    ct, st = np.cos(t)[lv - 1], np.sin(t)[lv - 1]
    x, y = dx - cx[lv - 1], dy - cy[lv - 1]
    u = x * ct + y * st
    v = -x * st + y * ct
    n = np.maximum(np.bincount(lv, minlength=m)[1:], 1)

    def mean(w):
        return np.bincount(lv, weights=w, minlength=m)[1:] / n

    u2 = u * u
    mu2 = mean(u2)
    skew = mean(u2 * u) / np.maximum(mu2, 1e-9) ** 1.5
    w = u2 - mu2[lv - 1]
    bend = 2.0 * mean(v * w) / np.maximum(mean(w * w), 1e-9) * major
    small = n < 6
    return np.where(small, 0.0, skew), np.where(small, 0.0, bend)


def blob_table(labels: np.ndarray, k: int) -> BlobTable:
    """The blob table of a label image with labels 1..k (PCA ellipse per label).

    Parameters
    ----------
    labels : ndarray, shape (h, w), int
        0 = background, 1..k = blobs (every label present).
    k : int

    Returns
    -------
    BlobTable
        As :func:`find_blobs`.
    """
    if k == 0:
        return _empty_blobs()
    nz = cv2.findNonZero((labels > 0).view(np.uint8))
    nz = nz.reshape(-1, 2)  # (N, 1, 2) or (N, 2) depending on the OpenCV version
    xs, ys = nz[:, 0], nz[:, 1]
    return _blob_rows(xs, ys, labels[ys, xs], k)


def split_blobs(
    diff: np.ndarray,
    labels: np.ndarray,
    blobs: BlobTable | pd.DataFrame,
    threshold: float,
    big_area: float,
    min_area: int,
    levels: tuple[float, ...] = SPLIT_LEVELS,
) -> tuple[np.ndarray, BlobTable | pd.DataFrame]:
    """Split blobs that hold touching fish at higher contrast thresholds.

    Fish that touch usually touch with their faint fins and tails; their dark bodies stay
    apart. A blob of at least ``big_area`` pixels is re-thresholded at ``threshold *
    level`` for increasing ``levels`` until it falls into two or more cores of at least
    ``min_area`` pixels (and a fifth of the largest core); its pixels are then shared among
    the cores by nearest core pixel, so each piece keeps its fins and tail and its centroid
    stays comparable with that of an isolated fish.

    Parameters
    ----------
    diff : ndarray, shape (h, w), float
        Contrast to the background (:func:`contrast`), grey levels.
    labels, blobs
        From :func:`find_blobs`.
    threshold : float
        The detection threshold, grey levels.
    big_area : float
        Blobs with fewer pixels are left alone, px.
    min_area : int
        Smallest core, px.
    levels : tuple of float
        Threshold multipliers tried in order.

    Returns
    -------
    labels, blobs
        As :func:`find_blobs`; a split blob's first piece keeps its label, the others are
        numbered after the existing blobs.
    """
    big = np.asarray(blobs["label"])[np.asarray(blobs["area"]) >= big_area]
    if big.size == 0:
        return labels, blobs
    labels = labels.copy()
    k = len(blobs)
    changed = False
    slices = ndimage.find_objects(labels)
    for lab in big:
        sl = slices[lab - 1]
        region = labels[sl] == lab
        d = diff[sl]
        for level in levels:
            core = (region & (d > threshold * level)).astype(np.uint8)
            n_c, cl, st, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
            area = st[1:, cv2.CC_STAT_AREA]
            ok = area >= max(min_area, 0.2 * area.max(initial=0))
            if ok.sum() < 2:
                if not area.size or area.max() < min_area:
                    break  # the cores only shrink from here
                continue
            keep = np.zeros(n_c, dtype=np.int64)
            keep[1:][ok] = np.arange(1, int(ok.sum()) + 1)
            cores = keep[cl]
            # nearest core pixel for every pixel of the blob
            _, (iy, ix) = ndimage.distance_transform_edt(cores == 0, return_indices=True)
            piece = cores[iy, ix]
            new = np.where(piece == 1, lab, k + piece - 1).astype(labels.dtype)
            labels[sl][region] = new[region]
            k += int(ok.sum()) - 1
            changed = True
            break
    if not changed:
        return labels, blobs
    return labels, blob_table(labels, k)


def detect_frame(
    frame: np.ndarray,
    background: np.ndarray,
    polarity: str,
    threshold: float,
    min_area: int,
    max_foreground: float,
) -> tuple[np.ndarray, np.ndarray, BlobTable, bool]:
    """One frame's blobs against the background (the detection step of the 2D tracker).

    Parameters
    ----------
    frame, background : ndarray, shape (h, w), uint8
    polarity : str
        ``dark`` or ``bright`` fish.
    threshold : float
        Grey levels.
    min_area : int
        px.
    max_foreground : float
        A frame with a larger share of foreground pixels (a dropped, flashed or shaken
        frame, not fish) is taken as empty.

    Returns
    -------
    diff : ndarray, shape (h, w), uint8
        The contrast image.
    labels, blobs
        As :func:`find_blobs`.
    odd : bool
        The frame was taken as empty.
    """
    diff = contrast(frame, background, polarity)
    mask = mask_from_contrast(diff, threshold)
    odd = bool(np.count_nonzero(mask) > max_foreground * mask.size)
    if odd:
        mask[:] = False
    labels, blobs = find_blobs(mask, min_area)
    return diff, labels, blobs, odd


def pack_labels(labels: np.ndarray, blobs: BlobTable) -> tuple:
    """A label image as its blobs' bounding-box crops (small, to send between processes).

    Every labelled pixel lies in its blob's box (``x0, y0, x1, y1``, end exclusive), so
    :func:`unpack_labels` rebuilds the image exactly.

    Returns
    -------
    tuple
        ``(shape, boxes, crops)``: (h, w); ndarray (k, 4) int64; list of k int32 arrays.
    """
    if len(blobs):
        boxes = np.column_stack([np.asarray(blobs[c], np.int64) for c in ("x0", "y0", "x1", "y1")])
    else:
        boxes = np.zeros((0, 4), np.int64)
    crops = [labels[y0:y1, x0:x1].copy() for x0, y0, x1, y1 in boxes]
    return labels.shape, boxes, crops


def unpack_labels(packed: tuple) -> np.ndarray:
    """The label image of :func:`pack_labels`' output, shape (h, w), int32 (a new array)."""
    return LabelCanvas().rebuild(packed)


class LabelCanvas:
    """Rebuilds a stream of :func:`pack_labels` outputs into one reused label image.

    Only the previous frame's boxes are cleared: a 1280 x 1024 int32 image allocated and
    zeroed per frame cost the filter's thread 0.7 ms a frame (synthetic 5 fish).
    The image :meth:`rebuild` returns is valid until its next call.
    """

    def __init__(self) -> None:
        self._labels: np.ndarray | None = None
        self._boxes = np.zeros((0, 4), np.int64)

    def rebuild(self, packed: tuple) -> np.ndarray:
        """The label image of ``packed``, shape (h, w), int32 (this canvas's buffer)."""
        shape, boxes, crops = packed
        if self._labels is None or self._labels.shape != tuple(shape):
            self._labels = np.zeros(shape, np.int32)
        else:
            for x0, y0, x1, y1 in self._boxes:
                self._labels[y0:y1, x0:x1] = 0
        for (x0, y0, x1, y1), crop in zip(boxes, crops, strict=True):
            self._labels[y0:y1, x0:x1] = crop  # overlapping boxes hold the same pixels
        self._boxes = boxes
        return self._labels


def detect_frames(frames, background, polarity, threshold, min_area, max_foreground):
    """:func:`detect_frame` over an iterable of frames, for a child process
    (:func:`zf3d.threads.prefetch_process`): yields ``(packed labels, blobs, odd)``."""
    for frame in frames:
        _, labels, blobs, odd = detect_frame(
            frame, background, polarity, threshold, min_area, max_foreground
        )
        yield pack_labels(labels, blobs), blobs, odd

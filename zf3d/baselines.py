"""Baseline 2D trackers to compare :mod:`zf3d.track2d` against.

:func:`hungarian_nn` links per-frame blob centroids frame to frame by the Hungarian
algorithm on Euclidean distance, with a fixed number of identities: no motion model, no
handling of merged blobs (a merged blob takes one fish, the others coast). The
detections come from :func:`detect_source`, which reproduces exactly the background,
polarity, foreground mask and blobs that :func:`zf3d.track2d.track_source` uses, so both
trackers see the same detections.

Units: positions and lengths in px (x along columns, y down the rows), angles in deg in the
image frame, time in frames.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from zf3d.detect import estimate_background, find_blobs, foreground_mask, polarity
from zf3d.errors import Zf3dError
from zf3d.track2d import (
    HEAD_MIN_STEP_PX,
    OUTPUT_COLUMNS,
    blob_xy,
    head_direction,
    params_with_defaults,
)

log = logging.getLogger(__name__)

_UNSEEN_COST = 1e6  # cost of giving a blob to an identity never seen (coasting ones first)


def detect_source(source, params: dict | None = None) -> Iterator[pd.DataFrame]:
    """Per-frame blob tables of a :class:`zf3d.io.video.FrameSource`.

    The background is the median of ``source.sample(background_frames)`` and the polarity
    (if "auto") is decided on the same sample, as in :func:`zf3d.track2d.track_source`.

    Parameters
    ----------
    source : zf3d.io.video.FrameSource
    params : dict, optional
        ``track2d`` parameters; ``threshold`` (grey levels), ``polarity``,
        ``min_area_px`` (px) and ``background_frames`` are used.

    Yields
    ------
    DataFrame
        One per frame, in order: the blob table of :func:`zf3d.detect.find_blobs`
        (``label, x, y, area, major, minor, angle``; px, px^2, deg).

    Raises
    ------
    Zf3dError
        Bad parameters or frames.
    """
    p = params_with_defaults(params)
    sample = source.sample(int(p["background_frames"]))
    background = estimate_background(sample)
    pol = p["polarity"]
    if pol == "auto":
        pol = polarity(sample, background)
        log.info("%s: fish polarity %s", getattr(source, "path", "source"), pol)
    for frame in source:
        mask = foreground_mask(np.asarray(frame), background, p["threshold"], pol)
        yield find_blobs(mask, p["min_area_px"])[1]


def hungarian_nn(
    detections: Iterable[pd.DataFrame], n_fish: int, max_dist_px: float
) -> pd.DataFrame:
    """Frame-to-frame Hungarian nearest-neighbour linking with ``n_fish`` identities.

    Each frame, the identities with a position are matched to the blob centroids by
    :func:`scipy.optimize.linear_sum_assignment` on the distance to their last position;
    pairs farther than ``max_dist_px`` are not linked. An unmatched identity coasts at its
    last position. Blobs left over then fill the identities left unmatched (the nearest
    coasting identities first, by a second assignment without gate, then identities not
    seen yet), so lost identities are taken up again by new blobs.

    Parameters
    ----------
    detections : iterable of BlobTable or DataFrame
        Per-frame blob tables (frame number = position in the iterable) with ``x, y``
        (px) and optionally ``major, minor`` (px) and ``angle`` (deg), e.g. from
        :func:`detect_source`.
    n_fish : int
        Number of identities, 0..n_fish-1.
    max_dist_px : float
        Largest frame-to-frame displacement that is linked, px.

    Returns
    -------
    DataFrame
        The columns of :func:`zf3d.track2d.track`: ``frame, id, x, y, major, minor, angle,
        n_in_blob, coasting``. ``angle`` is the head direction (body axis oriented along the
        motion, deg, (-180, 180]); ``n_in_blob`` is 1 for a linked identity and 0 for a
        coasting one. An identity has rows from the frame of its first blob on, so there
        are exactly ``n_fish`` rows per frame from the first frame that showed (in total)
        ``n_fish`` blobs.

    Raises
    ------
    Zf3dError
        Bad ``n_fish`` or ``max_dist_px``, or no blob in any frame.
    """
    if int(n_fish) != n_fish or n_fish < 1:
        raise Zf3dError(f"n_fish = {n_fish!r}: must be a positive integer")
    if not max_dist_px > 0:
        raise Zf3dError(f"max_dist_px = {max_dist_px!r}: must be > 0")
    n = int(n_fish)
    pos = np.full((n, 2), np.nan)
    shape = np.full((n, 2), np.nan)  # major, minor
    head = np.zeros(n)
    seen = np.zeros(n, dtype=bool)
    rows: list[np.ndarray] = []
    n_frames = 0
    for t, blobs in enumerate(detections):
        n_frames += 1
        bxy = blob_xy(blobs) if len(blobs) else np.zeros((0, 2))
        k = len(bxy)
        bmaj, bmin, bang = (
            np.asarray(blobs[c], float) if c in blobs else np.full(k, np.nan)
            for c in ("major", "minor", "angle")
        )
        match = np.full(n, -1, dtype=np.int64)  # blob index per identity
        if k:
            tracks = np.flatnonzero(seen)
            if tracks.size:
                d = np.linalg.norm(pos[tracks, None, :] - bxy[None], axis=-1)
                r, c = linear_sum_assignment(d)
                ok = d[r, c] <= max_dist_px
                match[tracks[r[ok]]] = c[ok]
            free_b = np.setdiff1d(np.arange(k), match[match >= 0])
            free_i = np.flatnonzero(match < 0)
            if free_b.size and free_i.size:
                d = np.linalg.norm(np.nan_to_num(pos[free_i, None, :]) - bxy[None, free_b], axis=-1)
                d[~seen[free_i]] = _UNSEEN_COST
                r, c = linear_sum_assignment(d)
                match[free_i[r]] = free_b[c]
        linked = match >= 0
        if linked.any():
            j = match[linked]
            new = bxy[j]
            step = new - pos[linked]
            moving = seen[linked] & (np.hypot(step[:, 0], step[:, 1]) > HEAD_MIN_STEP_PX)
            ref = np.where(moving, np.degrees(np.arctan2(step[:, 1], step[:, 0])), head[linked])
            axis = np.where(np.isnan(bang[j]), ref, bang[j])
            head[linked] = head_direction(axis, ref)
            pos[linked] = new
            shape[linked] = np.stack([bmaj[j], bmin[j]], axis=-1)
            seen |= linked
        ids = np.flatnonzero(seen)
        if ids.size:
            rows.append(
                np.column_stack(
                    [
                        np.full(ids.size, t),
                        ids,
                        pos[ids],
                        shape[ids],
                        head[ids],
                        linked[ids].astype(float),
                        (~linked[ids]).astype(float),
                        np.full(ids.size, np.nan),  # bend: not measured
                    ]
                )
            )
    if not rows:
        raise Zf3dError(f"hungarian_nn: no blob in any of {n_frames} frames")
    df = pd.DataFrame(np.concatenate(rows), columns=OUTPUT_COLUMNS)
    df = df.astype({"frame": np.int64, "id": np.int64, "n_in_blob": np.int64, "coasting": bool})
    log.info(
        "hungarian_nn: %d identities over %d frames (%.1f %% coasting rows)",
        n,
        df["frame"].nunique(),
        100.0 * df["coasting"].mean(),
    )
    return df

"""CLEAR-MOT and identity metrics of a result table against ground truth (py-motmetrics).

Both tables have ``frame, id`` and positions ``x, y`` (2D, px) or ``x, y, z`` (3D, mm), in
the same frame and units; a point matches a truth point when their Euclidean distance is
below the threshold.
"""

from __future__ import annotations

import logging

import motmetrics as mm
import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from zf3d.errors import Zf3dError
from zf3d.io.tables import COV_COLUMNS, covariance_matrices

log = logging.getLogger(__name__)

METRICS = {
    "mota": "MOTA",
    "motp": "MOTP",
    "idf1": "IDF1",
    "num_switches": "IDs",
    "mostly_tracked": "MT",
    "mostly_lost": "ML",
    "num_false_positives": "FP",
    "num_misses": "FN",
    "num_fragmentations": "Frag",
    "precision": "Prec",
    "recall": "Rec",
    "num_frames": "frames",
    "num_unique_objects": "GT ids",
}


def position_columns(result: pd.DataFrame, gt: pd.DataFrame) -> list[str]:
    """``["x", "y", "z"]`` when both tables have ``z``, else ``["x", "y"]``."""
    return ["x", "y", "z"] if "z" in result.columns and "z" in gt.columns else ["x", "y"]


def gap_predictions(
    res_xy: np.ndarray, gt_xy: np.ndarray, threshold: float, n_missing: int
) -> np.ndarray:
    """Predictions that stand for objects the truth leaves out of a frame.

    The predictions that an optimal one-to-one matching (distance < ``threshold``) leaves
    unmatched, at most ``n_missing`` of them, farthest from any truth point first.

    Parameters
    ----------
    res_xy : ndarray, shape (n_res, d)
    gt_xy : ndarray, shape (n_gt, d)
    threshold : float
    n_missing : int
        Objects known to be present but absent from the truth in this frame.

    Returns
    -------
    ndarray, shape (n_res,), bool
        True for the predictions to leave out of the scoring.
    """
    out = np.zeros(len(res_xy), dtype=bool)
    if n_missing <= 0 or len(res_xy) == 0:
        return out
    if len(gt_xy) == 0:
        nearest = np.full(len(res_xy), np.inf)
        unmatched = np.arange(len(res_xy))
    else:
        d = np.linalg.norm(res_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
        big = threshold * 1e3 + d.max()
        r, c = linear_sum_assignment(np.where(d < threshold, d, big))
        matched = r[d[r, c] < threshold]
        unmatched = np.setdiff1d(np.arange(len(res_xy)), matched)
        nearest = d.min(axis=1)
    far_first = unmatched[np.argsort(-nearest[unmatched], kind="stable")]
    out[far_first[:n_missing]] = True
    return out


def crossing_partners(
    gt: pd.DataFrame,
    radius: float,
    max_gap: int | None = None,
    cols: list[str] | None = None,
) -> np.ndarray:
    """Truth rows that stand for a crossing the truth leaves out.

    A reference that drops a fish while it crosses another (the id has no row there)
    often keeps the other fish of the crossing, at the centre of their merged blob (the
    FastTrack reference: such rows have about twice the fish's body area). That row is
    not a body position. A row is a crossing partner when, in its frame, an id without a
    row there (but with rows before and after) is expected within ``radius`` of it, by
    linear interpolation between that id's rows around the gap, and it is the row
    nearest to that expected position.

    Parameters
    ----------
    gt : DataFrame
        ``frame, id`` and positions ``x, y`` (px) or ``x, y, z`` (mm); one row per frame
        and id, any order.
    radius : float
        Largest distance from the missing fish's expected position, in the table's units.
    max_gap : int, optional
        Only gaps of at most this many frames are crossings (a fish that left the view
        for long is not expected anywhere). Default: any length.
    cols : list of str, optional
        Position columns (default: ``x, y`` and ``z`` when present), e.g. those the
        scoring uses.

    Returns
    -------
    ndarray, shape (len(gt),), bool
        True for the crossing partners, in the rows' order (scored like the fish the truth
        leaves out: ``evaluate(result, gt[~crossing_partners(gt, r)], ..., frames="gt",
        n_objects=n)``).

    Raises
    ------
    Zf3dError
        ``radius`` not positive, a frame number that is not a whole number, or an id with
        several rows in one frame.
    """
    if not radius > 0:
        raise Zf3dError(f"crossing radius {radius}: must be a positive distance")
    cols = list(cols) if cols is not None else position_columns(gt, gt)
    out = np.zeros(len(gt), dtype=bool)
    ok = gt[cols].notna().all(axis=1).to_numpy()
    if not ok.any():
        return out
    fr = gt["frame"].to_numpy(float)[ok]
    whole = np.isfinite(fr) & (fr == np.round(fr))
    if not whole.all():
        raise Zf3dError(
            f"crossing_partners: frame {fr[~whole][0]!r} is not a whole number; frames count "
            "from 0 in steps of 1"
        )
    frames, fpos = np.unique(fr.astype(np.int64), return_inverse=True)
    ids, col = np.unique(gt["id"].to_numpy()[ok], return_inverse=True)
    key = fpos * len(ids) + col
    uniq, counts = np.unique(key, return_counts=True)
    if (counts > 1).any():
        k = int(uniq[counts > 1][0])
        raise Zf3dError(
            f"crossing_partners: id {ids[k % len(ids)]!r} has {int(counts.max())} rows in "
            f"frame {frames[k // len(ids)]}; the truth needs one row per frame and id"
        )
    xy = np.full((len(frames), len(ids), len(cols)), np.nan)
    xy[fpos, col] = gt[cols].to_numpy(float)[ok]
    row = np.full(xy.shape[:2], -1)
    row[fpos, col] = np.flatnonzero(ok)
    present = row >= 0
    # expected positions inside each id's gaps (not before its first or after its last
    # row), interpolated over frame numbers (frames without any row are not in the grid)
    expected = np.stack(
        [
            pd.DataFrame(xy[..., a], index=frames)
            .interpolate(method="index", limit_area="inside")
            .to_numpy()
            for a in range(len(cols))
        ],
        axis=-1,
    )
    missing = ~present & ~np.isnan(expected[..., 0])
    if max_gap is not None:
        seen = pd.DataFrame(np.where(present, frames[:, None], np.nan))
        gap = seen.bfill().to_numpy() - seen.ffill().to_numpy() - 1
        missing &= gap <= max_gap
    for fi in np.flatnonzero(missing.any(axis=1) & present.any(axis=1)):
        here = np.flatnonzero(present[fi])
        d = np.linalg.norm(expected[fi, missing[fi]][:, None] - xy[fi, here][None], axis=-1)
        near = d.argmin(axis=1)
        hit = d[np.arange(len(near)), near] <= radius
        out[row[fi, here[near[hit]]]] = True
    return out


def accumulate(
    result: pd.DataFrame,
    gt: pd.DataFrame,
    threshold: float,
    frames: str = "all",
    n_objects: int | None = None,
) -> mm.MOTAccumulator:
    """Build a motmetrics accumulator frame by frame.

    Parameters
    ----------
    result, gt : DataFrame
        Columns ``frame, id`` and the position columns; rows with NaN positions are ignored.
    threshold : float
        Largest matching distance, in the tables' units (mm or px).
    frames : {"all", "gt"}
        Score every frame of either table, or only the frames the truth has (for references
        with gaps, e.g. crossings left out).
    n_objects : int, optional
        The known number of objects. In a frame where the truth has ``k < n_objects``
        points, up to ``n_objects - k`` predictions without a truth point within
        ``threshold`` are left out (:func:`gap_predictions`): they are the objects the
        truth omits there (e.g. fish during a crossing), neither false positives nor
        identity errors, as in the ignore regions of the MOTChallenge benchmarks.
        Default: every prediction counts.
    """
    if threshold <= 0:
        raise Zf3dError(f"--threshold must be positive, got {threshold}")
    cols = position_columns(result, gt)
    result = result.dropna(subset=cols)
    gt = gt.dropna(subset=cols)
    acc = mm.MOTAccumulator(auto_id=False)
    all_frames = np.union1d(gt["frame"].unique(), result["frame"].unique())
    if frames == "gt":
        all_frames = np.unique(gt["frame"])
    gt_by = dict(tuple(gt.groupby("frame")))
    res_by = dict(tuple(result.groupby("frame")))
    empty = pd.DataFrame(columns=["id", *cols])
    for f in all_frames:
        g = gt_by.get(f, empty)
        r = res_by.get(f, empty)
        if n_objects is not None and len(g) < n_objects and len(r):
            skip = gap_predictions(
                r[cols].to_numpy(float), g[cols].to_numpy(float), threshold, n_objects - len(g)
            )
            r = r[~skip]
        # norm2squared_matrix returns squared distances (NaN beyond max_d2): take the root
        # so MOTP is in the tables' units.
        d2 = mm.distances.norm2squared_matrix(
            g[cols].to_numpy(float), r[cols].to_numpy(float), max_d2=threshold**2
        )
        acc.update(g["id"].to_numpy(), r["id"].to_numpy(), np.sqrt(d2), frameid=int(f))
    return acc


def evaluate(
    result: pd.DataFrame,
    gt: pd.DataFrame,
    threshold: float,
    frames: str = "all",
    n_objects: int | None = None,
) -> dict:
    """Compute MOTA, MOTP, IDF1, ID switches, MT, ML, FP, FN and more.

    ``threshold``, ``frames`` and ``n_objects`` as in :func:`accumulate`.

    Returns
    -------
    dict
        Metric name (``mota``, ``idf1``, ``num_switches``, ...) to value; plus ``dims``
        (2 or 3) and ``threshold``. MOTP is the mean distance of matches (mm or px);
        ``rmse`` their root mean square (None without a match).
    """
    acc = accumulate(result, gt, threshold, frames=frames, n_objects=n_objects)
    mh = mm.metrics.create()
    summary = mh.compute(acc, metrics=list(METRICS), name="result")
    out = {k: _plain(summary.loc["result", k]) for k in METRICS}
    ev = acc.mot_events
    d = ev.loc[ev["Type"].isin(["MATCH", "SWITCH"]), "D"].to_numpy(float)
    out["rmse"] = float(np.sqrt(np.mean(d**2))) if d.size else None
    out["dims"] = len(position_columns(result, gt))
    out["threshold"] = float(threshold)
    out.update(covariance_calibration(ev, result, gt))
    return out


#: chi-square quantile of 3 degrees of freedom at 0.5 and 0.9: the median and the 90 %
#: ellipsoid of a 3D Gaussian error, in squared Mahalanobis distance.
CHI2_3 = {0.5: 2.366, 0.9: 6.251}


def covariance_calibration(events: pd.DataFrame, result: pd.DataFrame, gt: pd.DataFrame) -> dict:
    """How well a 3D result's covariances describe its errors against the truth.

    For every matched pair (motmetrics ``MATCH`` / ``SWITCH`` events), the squared
    Mahalanobis distance ``d2 = e' C^-1 e`` of the error ``e`` (result - truth, mm) under
    the result's covariance ``C`` (the ``cov_*`` columns, mm^2). For calibrated
    covariances ``d2`` is chi-square with 3 degrees of freedom: median 2.37, 90 % below
    6.25. Matches stop at the threshold, so gross errors are not in it.

    Returns
    -------
    dict
        ``cov_median_d2`` and ``cov_within_90`` (share of matches with ``d2 <= 6.25``);
        empty if the result has no ``cov_*`` columns (2D, or an older table).
    """
    if not set(COV_COLUMNS) <= set(result.columns) or "z" not in gt.columns:
        return {}
    m = events[events["Type"].isin(["MATCH", "SWITCH"])].reset_index()
    keys = ["FrameId", "OId", "HId"]
    if not len(m):
        return {"cov_median_d2": None, "cov_within_90": None}
    m = m[keys].astype({"FrameId": int})
    cols = ["x", "y", "z"]
    r = result.dropna(subset=cols).rename(columns={"frame": "FrameId", "id": "HId"})
    g = gt.dropna(subset=cols).rename(columns={"frame": "FrameId", "id": "OId"})
    r = r.astype({"FrameId": int}).drop_duplicates(["FrameId", "HId"])
    g = g.astype({"FrameId": int}).drop_duplicates(["FrameId", "OId"])
    # motmetrics keeps the ids' own types: match them to the tables' before joining.
    m["OId"] = m["OId"].astype(g["OId"].dtype)
    m["HId"] = m["HId"].astype(r["HId"].dtype)
    j = m.merge(r[["FrameId", "HId", *cols, *COV_COLUMNS]], on=["FrameId", "HId"])
    j = j.merge(g[["FrameId", "OId", *cols]], on=["FrameId", "OId"], suffixes=("", "_gt"))
    cov = covariance_matrices(j)
    err = j[cols].to_numpy(float) - j[[c + "_gt" for c in cols]].to_numpy(float)
    ok = np.isfinite(cov).all(axis=(1, 2)) & (np.linalg.det(cov) > 0)
    if not ok.any():
        return {"cov_median_d2": None, "cov_within_90": None}
    d2 = np.einsum("ni,ni->n", err[ok], np.linalg.solve(cov[ok], err[ok][:, :, None])[..., 0])
    return {
        "cov_median_d2": float(np.median(d2)),
        "cov_within_90": float(np.mean(d2 <= CHI2_3[0.9])),
    }


def _plain(v):
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def format_table(metrics: dict) -> str:
    """A two-line text table of the metrics, in the usual MOT order."""
    heads, vals = [], []
    for k, label in METRICS.items():
        v = metrics.get(k)
        heads.append(label)
        if v is None:
            vals.append("-")
        elif isinstance(v, float):
            vals.append(f"{v:.3f}" if k != "motp" else f"{v:.2f}")
        else:
            vals.append(str(v))
    widths = [max(len(h), len(v)) for h, v in zip(heads, vals, strict=True)]
    line1 = "  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True))
    line2 = "  ".join(v.rjust(w) for v, w in zip(vals, widths, strict=True))
    text = f"{line1}\n{line2}"
    if metrics.get("cov_median_d2") is not None:
        text += (
            f"\ncovariances: median squared Mahalanobis error {metrics['cov_median_d2']:.2f} "
            f"(calibrated: {CHI2_3[0.5]:.2f}), {100 * metrics['cov_within_90']:.1f} % of the "
            "matches inside their 90 % ellipsoid"
        )
    return text

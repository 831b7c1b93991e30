"""Offline identity stitching of 2D tracks across merges (forward and backward motion).

The particle filter decides identities online, when fish separate, from the particles it has
then. Offline, the motion after the separation is known too. This module cuts each fish's
track into *tracklets*, the runs of frames where the fish is alone in its blob, and
re-decides which tracklet continues which after every merge, with both motion directions:

1. **Tracklets**: maximal runs of consecutive rows of one id with ``n_in_blob == 1`` and
   ``coasting`` False, and no coasting fish within ``LOST_NEAR`` body lengths
   (:func:`confident`).
2. **Motion statistics** from the tracklets themselves: the per-axis robust spread of the
   second difference of position (``sigma_a``, px/frame^2) and the largest plausible step.
3. **Link costs** between the end of tracklet A (frame ``t_e``, position ``p_e``, velocity
   ``v_e``) and the start of tracklet B (``t_s > t_e``, ``p_s``, ``v_s``), gap ``g = t_s -
   t_e``: the Gaussian negative log-likelihood of B's start under A's constant-velocity
   extrapolation, plus that of A's end under B's backward extrapolation, with a variance
   that grows with the gap as for white-noise acceleration, ``sigma_p^2 + sigma_v^2 g^2 +
   sigma_a^2 g^3 / 3``; plus a body-length term. The link the filter made (same id) gets
   ``pf_bonus``, so the filter's decision stands unless the motion says otherwise.
4. **Assignment**: every tracklet end that is not its id's last links to exactly one
   tracklet start that is not its id's first, by a minimum-weight full bipartite matching
   (:func:`scipy.sparse.csgraph.min_weight_full_bipartite_matching`, sparse because of the
   gates; the filter's own links are always feasible, so a full matching exists). Chains of
   linked tracklets are the new identities: exactly as many as the filter had.
   After a merge of more than ``max_group`` fish the filter's own link is the only one
   (:func:`gap_group`): in a shoal, fish swim side by side and turn together, so the
   constant-velocity motion at the two ends of a long merge is a poor guide, while the
   joint filter followed them through it (synthetic 10 fish, 640 x 512, 2 videos x 3
   tracker seeds: of 105 links the stitch changed, 53 had been right and 29 wrong; 47 of
   the 53 after merges of 4-9 fish).
5. **Gap rows**: in frames where a fish is in a merged blob, the filter's rows of the merged
   fish are shared among the chains in a gap by a Hungarian assignment on the distance to
   each chain's cubic Hermite interpolation across its gap.

Units: px and frames. Tables in and out have the columns of :func:`zf3d.track2d.track`.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import min_weight_full_bipartite_matching

from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

DEFAULTS: dict = {"enabled": True, "max_gap_frames": 300, "pf_bonus": 1.0, "max_group": 3}

LENGTH_HUBER = 2.0  # length_noise: the length term is quadratic up to this many sigma, then linear
VELOCITY_FRAMES = 4  # frames at a tracklet end used for its velocity
SIGMA_P_PX = 1.0  # position noise of an isolated fish, px
GATE_MARGIN_PX = 10.0  # slack of the speed gate, px
CONTINUITY_PX = 3.0  # gap rows: bonus (as a distance) for keeping the previous frame's row
DIMS = ("x", "y")  # position columns (2D tracks; 3D tracks use x, y, z)
LOST_NEAR = 1.0  # body lengths: an isolated fish this close to a coasting one is not confident
LOST_BLOCK_FRAMES = 2000  # confident(): frames per block of the isolated x lost pairs
FLICKER_ACC = 5.0  # undo_flickers: both fish's second differences above this many sigma_a
FLICKER_GAIN = 2.0  # ... and exchanging their rows makes the squared sum this many times smaller
AGREE_PX = 1e-3  # join_chunks: two chunks agree on a frame where every fish is this close


def params_with_defaults(params: dict | None) -> dict:
    """The ``track2d.stitch`` parameters with defaults, checked.

    Raises
    ------
    Zf3dError
        Unknown key or out-of-range value.
    """
    p = {**DEFAULTS, **(params or {})}
    unknown = sorted(set(p) - set(DEFAULTS))
    if unknown:
        raise Zf3dError(
            f"track2d.stitch: unknown key(s) {', '.join(unknown)}; known: {', '.join(DEFAULTS)}"
        )
    if not isinstance(p["enabled"], bool):
        raise Zf3dError(f"track2d.stitch.enabled = {p['enabled']!r}: must be true or false")
    if int(p["max_gap_frames"]) < 1:
        raise Zf3dError(f"track2d.stitch.max_gap_frames = {p['max_gap_frames']!r}: must be >= 1")
    if float(p["pf_bonus"]) < 0:
        raise Zf3dError(f"track2d.stitch.pf_bonus = {p['pf_bonus']!r}: must be >= 0")
    g = p["max_group"]
    if isinstance(g, bool) or not isinstance(g, (int, np.integer)) or g < 0:
        raise Zf3dError(f"track2d.stitch.max_group = {g!r}: must be an integer >= 0 (0: no limit)")
    return p


def confident(df: pd.DataFrame) -> np.ndarray:
    """Rows where the fish is alone in its blob and no lost fish is next to it.

    ``n_in_blob == 1``, not coasting, and no coasting fish of the same frame within
    ``LOST_NEAR`` body lengths (``major``, when the table has it): a fish the filter lost
    next to a blob it gave to one fish is most likely hidden in that blob (FastTrack
    frames 27-28: two fish end to end along the wall, one long blob, given to one of them
    while the other coasted). Such rows would cut a merge into two and make a tracklet of
    two fish.

    Parameters
    ----------
    df : DataFrame
        ``n_in_blob, coasting``; with ``major`` also ``frame, x, y`` (px), any row order
        and index.

    Returns
    -------
    ndarray, shape (len(df),), bool
    """
    conf = (df["n_in_blob"].to_numpy() == 1) & ~df["coasting"].to_numpy(bool)
    lost = df["coasting"].to_numpy(bool)
    if "major" in df:
        lost = lost & np.isfinite(df["frame"].to_numpy(float))
    if "major" not in df or not lost.any() or not conf.any():
        return conf
    iso = df.loc[conf, ["frame", "x", "y", "major"]].assign(_row=np.flatnonzero(conf))
    iso = iso.sort_values("frame", kind="stable")
    gone = df.loc[lost, ["frame", "x", "y"]].sort_values("frame", kind="stable")
    # pairs of a frame's isolated and lost fish, in blocks of frames (bounded memory on
    # long recordings of many fish)
    f_iso, f_gone = iso["frame"].to_numpy(float), gone["frame"].to_numpy(float)
    first = np.floor(f_gone[0])
    edges = first + LOST_BLOCK_FRAMES * np.arange((f_gone[-1] - first) // LOST_BLOCK_FRAMES + 2)
    cut_iso, cut_gone = np.searchsorted(f_iso, edges), np.searchsorted(f_gone, edges)
    for j in range(len(edges) - 1):
        a = iso.iloc[cut_iso[j] : cut_iso[j + 1]]
        b = gone.iloc[cut_gone[j] : cut_gone[j + 1]]
        if not len(a) or not len(b):
            continue
        near = a.merge(b, on="frame", suffixes=("", "_lost"))
        d = np.hypot(near["x"] - near["x_lost"], near["y"] - near["y_lost"])
        conf[near.loc[(d <= LOST_NEAR * near["major"]).to_numpy(), "_row"].to_numpy()] = False
    return conf


def tracklet_labels(df: pd.DataFrame) -> np.ndarray:
    """Tracklet number of every row (runs of confident consecutive frames per id), -1 elsewhere.

    Parameters
    ----------
    df : DataFrame
        ``frame, id, n_in_blob, coasting`` (and ``x, y, major``, see :func:`confident`);
        any row order.

    Returns
    -------
    ndarray, shape (len(df),), int
        Tracklets are numbered 0.. in (id, frame) order.
    """
    order = np.lexsort((df["frame"].to_numpy(), df["id"].to_numpy()))
    conf = confident(df)[order]
    fid = df["id"].to_numpy()[order]
    frm = df["frame"].to_numpy()[order]
    new = conf.copy()
    new[1:] &= ~(conf[:-1] & (fid[1:] == fid[:-1]) & (frm[1:] == frm[:-1] + 1))
    lab_sorted = np.where(conf, np.cumsum(new) - 1, -1)
    out = np.empty_like(lab_sorted)
    out[order] = lab_sorted
    return out


def _tracklet_table(df: pd.DataFrame, lab: np.ndarray, dims=DIMS) -> pd.DataFrame:
    """One row per tracklet: id, first and last frame, end positions (``x0, x1, ...``) and
    velocities (``vx0, vx1, ...``) per position column, median body length."""
    d = df.assign(seg=lab)[lab >= 0].sort_values(["seg", "frame"])
    g = d.groupby("seg", sort=True)
    first, last = g.head(VELOCITY_FRAMES), g.tail(VELOCITY_FRAMES)
    tab = pd.DataFrame({"id": g["id"].first(), "t0": g["frame"].first(), "t1": g["frame"].last()})
    for c in dims:
        tab[c + "0"], tab[c + "1"] = g[c].first(), g[c].last()
    tab["major"] = g["major"].median() if "major" in d else np.nan
    tab["n"] = g.size()
    tab["n_major"] = g["major"].count() if "major" in d else 0
    for name, part in (("0", first), ("1", last)):
        pg = part.groupby("seg")
        span = (pg["frame"].last() - pg["frame"].first()).to_numpy(float)
        for c in dims:
            dc = (pg[c].last() - pg[c].first()).to_numpy(float)
            with np.errstate(invalid="ignore", divide="ignore"):
                tab["v" + c + name] = np.where(span > 0, dc / span, 0.0)
    return tab


def gap_group(df: pd.DataFrame, lab: np.ndarray, values: np.ndarray | None = None) -> pd.Series:
    """Largest blob a fish shared (or largest of ``values``) in the gap after each tracklet.

    Parameters
    ----------
    df : DataFrame
        ``frame, id``, and ``n_in_blob`` unless ``values`` is given; any row order.
    lab : ndarray, shape (len(df),)
        From :func:`tracklet_labels`.
    values : ndarray of int, shape (len(df),), optional
        Per row, in ``df``'s order; default ``df["n_in_blob"]``.

    Returns
    -------
    Series of int, indexed by tracklet
        The largest value of the id's rows between the tracklet's end and the id's next
        tracklet (0: no such rows, e.g. after the id's last tracklet).
    """
    order = np.lexsort((df["frame"].to_numpy(), df["id"].to_numpy()))
    lab_s = lab[order]
    fid = df["id"].to_numpy()[order]
    # the tracklet each row follows: the last label seen so far within the id
    seen = pd.Series(np.where(lab_s >= 0, lab_s, np.nan)).groupby(fid).ffill().to_numpy()
    gap = (lab_s < 0) & ~np.isnan(seen)
    out = pd.Series(0, index=np.arange(lab.max(initial=-1) + 1), dtype=np.int64)
    if gap.any():
        vals = df["n_in_blob"].to_numpy() if values is None else np.asarray(values)
        nib = pd.Series(vals[order][gap])
        g = nib.groupby(seen[gap].astype(np.int64)).max()
        out.loc[g.index] = g.to_numpy()
    return out


def motion_statistics(df: pd.DataFrame, lab: np.ndarray, dims=DIMS) -> dict:
    """Motion spread of the confident runs, for the link costs.

    Returns
    -------
    dict
        ``sigma_a`` (robust per-axis std of the second difference of position, px/frame^2),
        ``speed`` (median step, px/frame), ``max_step`` (99.5th percentile step, px/frame),
        ``sigma_major`` (robust std of the body length about its tracklet median, px).
    """
    d = df.assign(seg=lab)[lab >= 0].sort_values(["seg", "frame"])
    seg = d["seg"].to_numpy()
    p = d[list(dims)].to_numpy(float)
    same1 = seg[1:] == seg[:-1]
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)[same1]
    same2 = same1[1:] & same1[:-1]
    acc = (p[2:] - 2.0 * p[1:-1] + p[:-2])[same2].ravel()
    if "major" in d:
        major = d["major"].to_numpy(float)
        dev = major - d.groupby("seg")["major"].transform("median").to_numpy(float)
        dev = dev[np.isfinite(dev)]
    else:
        dev = np.zeros(0)

    def mad(v: np.ndarray, floor: float) -> float:
        return max(1.4826 * float(np.median(np.abs(v))), floor) if v.size else floor

    return {
        "sigma_a": mad(acc, 0.3),
        "speed": float(np.median(step)) if step.size else 1.0,
        "max_step": float(np.percentile(step, 99.5)) if step.size else 20.0,
        "sigma_major": mad(dev, 1.0),
    }


def velocity_sigma(
    n: np.ndarray, sigma_a: float, speed: float, sigma_p: float = SIGMA_P_PX
) -> np.ndarray:
    """Std of a tracklet end's velocity (per axis), table units per frame.

    Parameters
    ----------
    n : ndarray of int
        Frames in the tracklet.
    sigma_a, speed : float
        From :func:`motion_statistics`.
    sigma_p : float
        Position noise of one frame's position, table units (0: filtered positions).

    Returns
    -------
    ndarray, shape of ``n``
        The velocity is the displacement over the last ``span = min(n, VELOCITY_FRAMES) - 1``
        steps: position noise ``sigma_p`` at both ends gives ``sqrt(2) sigma_p / span``,
        plus ``sigma_a`` of drift; a one-frame tracklet has no velocity, only the typical
        ``speed``. (Without the position term a velocity from one step was trusted as much
        as one from three: FastTrack, 9 tracker seeds, IDF1 0.943 -> 0.947; synthetic 5 fish
        0.955 -> 0.980.)
    """
    n = np.asarray(n)
    span = np.maximum(np.minimum(n, VELOCITY_FRAMES) - 1, 1)
    sv = np.sqrt(sigma_a**2 + 2.0 * sigma_p**2 / span**2)
    return np.where(n >= 2, sv, speed)


def link_costs(
    ends: pd.DataFrame,
    starts: pd.DataFrame,
    stats: dict,
    max_gap: int,
    pf_bonus: float | np.ndarray,
    dims=DIMS,
    locked: np.ndarray | None = None,
    length_noise: tuple[float, float] | None = None,
) -> coo_matrix:
    """Sparse costs of linking tracklet ends (rows) to tracklet starts (columns).

    Parameters
    ----------
    ends, starts : DataFrame
        Rows of the tracklet table (``id, t0, t1, x0, y0, x1, y1, vx0, vy0, vx1, vy1, major,
        n``; with ``length_noise`` also ``n_major``, the lengths behind each median).
    stats : dict
        From :func:`motion_statistics`; optionally ``velocity_noise``, the position noise
        that makes a tracklet end's velocity uncertain (default ``SIGMA_P_PX``; 0 for
        filtered positions, see :func:`stitch`).
    max_gap : int
        Largest gap ``t_s - t_e`` considered, frames.
    pf_bonus : float or ndarray, shape (len(ends),)
        Cost reduction of the filter's own link (same id), nats; per end or for all.
    locked : ndarray of bool, shape (len(ends),), optional
        Ends whose own link (the same id's next tracklet) is kept: it is their only
        candidate, and their own start is no other end's.
    length_noise : tuple of float, optional
        ``(sigma_median, sigma_frame)``: the length term becomes the robust negative
        log-likelihood of the two tracklets' median lengths differing by ``dm`` when each
        median has the error ``sigma_median`` plus ``sigma_frame / sqrt(n)`` for its ``n``
        lengths (in quadrature), Huber beyond :data:`LENGTH_HUBER` sigma (a tracklet's
        length can be far off, e.g. two overlapping fish taken for one). Without it: the
        ``0.25 (dm / sigma_major)^2`` of 2D tracks.

    Returns
    -------
    scipy.sparse.coo_matrix, shape (len(ends), len(starts))
        Positive costs; absent entries are infeasible links.
    """
    # Candidate pairs only: starts within (t_e, t_e + max_gap] of each end (sorted search),
    # plus the filter's own links, so memory grows with the pairs, not (ends x starts).
    te_all = ends["t1"].to_numpy(np.int64)
    ts_all = starts["t0"].to_numpy(np.int64)
    order = np.argsort(ts_all, kind="stable")
    lo = np.searchsorted(ts_all[order], te_all, side="right")
    hi = np.searchsorted(ts_all[order], te_all + int(max_gap), side="right")
    counts = hi - lo
    rows = np.repeat(np.arange(len(ends)), counts)
    offs = np.arange(rows.size) - np.repeat(np.cumsum(counts) - counts, counts)
    cols = order[np.repeat(lo, counts) + offs]
    # the filter's own link: the same id's next tracklet (tracklets are numbered by id, frame)
    pos_s = {int(k): c for c, k in enumerate(starts.index.to_numpy())}
    own_r, own_c = [], []
    for r, (k, fid) in enumerate(zip(ends.index.to_numpy(), ends["id"].to_numpy(), strict=True)):
        c = pos_s.get(int(k) + 1)
        if c is not None and starts["id"].iat[c] == fid:
            own_r.append(r)
            own_c.append(c)
    pairs = np.unique(
        np.concatenate([rows * len(starts) + cols, np.asarray(own_r, np.int64) * len(starts)
                        + np.asarray(own_c, np.int64)])
    )  # fmt: skip
    rows, cols = pairs // max(len(starts), 1), pairs % max(len(starts), 1)
    same = np.zeros(rows.size, bool)
    if own_r:
        own = np.asarray(own_r, np.int64) * len(starts) + np.asarray(own_c, np.int64)
        same = np.isin(pairs, own)
    g = (ts_all[cols] - te_all[rows]).astype(float)
    pe = ends[[c + "1" for c in dims]].to_numpy(float)[rows]
    ve = ends[["v" + c + "1" for c in dims]].to_numpy(float)[rows]
    ps = starts[[c + "0" for c in dims]].to_numpy(float)[cols]
    vs = starts[["v" + c + "0" for c in dims]].to_numpy(float)[cols]
    dist = np.linalg.norm(ps - pe, axis=-1)
    feasible = (g >= 1) & (g <= max_gap) & (dist <= stats["max_step"] * 1.5 * g + GATE_MARGIN_PX)
    feasible |= same  # the filter's own link is always a candidate
    if locked is not None and own_r:
        own_r_a, own_c_a = np.asarray(own_r, np.int64), np.asarray(own_c, np.int64)
        lock_r = np.asarray(locked, bool)[own_r_a]
        end_locked = np.zeros(len(ends), bool)
        end_locked[own_r_a[lock_r]] = True
        start_locked = np.zeros(len(starts), bool)
        start_locked[own_c_a[lock_r]] = True
        feasible &= same | ~(end_locked[rows] | start_locked[cols])
    gg = np.maximum(g, 1.0)
    sa = stats["sigma_a"]
    vn = stats.get("velocity_noise", SIGMA_P_PX)
    sv_e = velocity_sigma(ends["n"].to_numpy()[rows], sa, stats["speed"], vn)
    sv_s = velocity_sigma(starts["n"].to_numpy()[cols], sa, stats["speed"], vn)
    var_e = SIGMA_P_PX**2 + (sv_e * gg) ** 2 + sa**2 * gg**3 / 3.0
    var_s = SIGMA_P_PX**2 + (sv_s * gg) ** 2 + sa**2 * gg**3 / 3.0
    r_f = ps - (pe + ve * gg[:, None])
    r_b = pe - (ps - vs * gg[:, None])
    half_d = 0.5 * len(dims)  # Gaussian normalisation: (d / 2) log(variance)
    cost = (
        0.5 * (r_f**2).sum(-1) / var_e
        + half_d * np.log(var_e)
        + 0.5 * (r_b**2).sum(-1) / var_s
        + half_d * np.log(var_s)
    )
    dm = ends["major"].to_numpy(float)[rows] - starts["major"].to_numpy(float)[cols]
    if length_noise is None:
        length_term = 0.25 * (dm / stats["sigma_major"]) ** 2
    else:
        s_med, s_frame = (float(x) for x in length_noise)
        if not (s_med > 0 and s_frame >= 0):
            raise Zf3dError(
                f"stitch: length_noise = {tuple(length_noise)!r}; sigma_median must be > 0 "
                "and sigma_frame >= 0"
            )
        n_e = np.maximum(ends["n_major"].to_numpy(float)[rows], 1.0)
        n_s = np.maximum(starts["n_major"].to_numpy(float)[cols], 1.0)
        sig = np.sqrt(2.0 * s_med**2 + s_frame**2 * (1.0 / n_e + 1.0 / n_s))
        z, k = np.abs(dm) / sig, LENGTH_HUBER
        length_term = np.where(z <= k, 0.5 * z**2, k * z - 0.5 * k**2) + np.log(sig)
    length_term = np.where(np.isfinite(dm), length_term, 0.0)
    cost += length_term
    cost -= np.where(same, np.broadcast_to(np.asarray(pf_bonus, float), len(ends))[rows], 0.0)
    rows, cols, c = rows[feasible], cols[feasible], cost[feasible]
    c = c - c.min() + 1.0 if c.size else c  # the matcher treats 0 as "no edge"
    return coo_matrix((c, (rows, cols)), shape=(len(ends), len(starts)))


def _hermite(p0, v0, p1, v1, t0, t1, t):
    """Cubic Hermite positions at frames ``t`` (shape (k,)) between two tracklet ends."""
    span = float(t1 - t0)
    s = ((t - t0) / span)[:, None]
    m0, m1 = v0 * span, v1 * span
    # a long gap would overshoot with the full tangents: cap them at the chord length
    chord = max(float(np.linalg.norm(p1 - p0)), 1.0)
    m0 = m0 * min(1.0, chord / max(float(np.linalg.norm(m0)), 1e-9))
    m1 = m1 * min(1.0, chord / max(float(np.linalg.norm(m1)), 1e-9))
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


def undo_flickers(df: pd.DataFrame, sigma_a: float, dims=DIMS) -> tuple[pd.DataFrame, int]:
    """Give two fish back their rows of a frame in which the filter exchanged them.

    A one-frame exchange shows as two fish of the same frame that both jump away and back:
    both second differences of position exceed ``FLICKER_ACC`` ``sigma_a``, and exchanging
    the two rows makes the sum of their squares at least ``FLICKER_GAIN`` times smaller
    (FastTrack frame 123: as a merge of three fish broke up, two of them, 30 px apart,
    traded blobs for one frame and traded back). Each row takes part in one exchange at
    most, the largest gains first.

    Parameters
    ----------
    df : DataFrame
        ``frame, id`` and the ``dims`` columns (with ``n_in_blob, coasting``: one of the
        two rows must be :func:`confident`); any row order.
    sigma_a : float
        Spread of the second difference of position of isolated fish, table units per
        frame^2 (:func:`motion_statistics`).
    dims : sequence of str
        Position columns.

    Returns
    -------
    DataFrame
        ``df`` with the ``id`` of the exchanged rows given back.
    int
        Exchanges undone.
    """
    if len(df) < 3:
        return df, 0
    order = np.lexsort((df["frame"].to_numpy(), df["id"].to_numpy()))
    pos = df[list(dims)].to_numpy(float)[order]
    fid = df["id"].to_numpy()[order]
    frm = df["frame"].to_numpy()[order]
    inner = np.zeros(len(df), bool)  # the same fish in the frames before and after
    inner[1:-1] = (fid[:-2] == fid[1:-1]) & (fid[2:] == fid[1:-1])
    inner[1:-1] &= (frm[:-2] == frm[1:-1] - 1) & (frm[2:] == frm[1:-1] + 1)
    acc = np.zeros(len(df))
    acc[1:-1] = np.linalg.norm(pos[2:] - 2.0 * pos[1:-1] + pos[:-2], axis=1)
    c = np.flatnonzero(inner & (acc > FLICKER_ACC * sigma_a))
    if c.size < 2:
        return df, 0
    # inside a merge the filter's rows are rough and shared out later (gap rows): one of
    # the two must be a fish alone in its blob
    alone = confident(df)[order] if "n_in_blob" in df else np.ones(len(df), bool)
    cand = pd.DataFrame({"frame": frm[c], "k": c})
    pairs = cand.merge(cand, on="frame", suffixes=("_a", "_b"))
    pairs = pairs[pairs["k_a"] < pairs["k_b"]]
    pairs = pairs[alone[pairs["k_a"].to_numpy()] | alone[pairs["k_b"].to_numpy()]]
    i, j = pairs["k_a"].to_numpy(), pairs["k_b"].to_numpy()
    kept = acc[i] ** 2 + acc[j] ** 2
    swapped = np.sum((pos[i + 1] - 2.0 * pos[j] + pos[i - 1]) ** 2, axis=1) + np.sum(
        (pos[j + 1] - 2.0 * pos[i] + pos[j - 1]) ** 2, axis=1
    )
    good = np.flatnonzero(FLICKER_GAIN * swapped < kept)
    ids = df["id"].to_numpy().copy()
    used = np.zeros(len(df), bool)
    n = 0
    for q in good[np.argsort(swapped[good] / kept[good], kind="stable")]:
        a, b = i[q], j[q]
        if used[a] or used[b]:
            continue
        used[a] = used[b] = True
        ids[order[a]], ids[order[b]] = fid[b], fid[a]
        n += 1
    return (df.assign(id=ids), n) if n else (df, 0)


def stitch(
    df: pd.DataFrame,
    params: dict | None = None,
    dims=DIMS,
    complete: bool = True,
    filtered: bool = False,
    length_noise: tuple[float, float] | None = None,
    max_gap_distance: float = np.inf,
) -> pd.DataFrame:
    """Re-decide identities across merges of a 2D track table.

    Parameters
    ----------
    df : DataFrame
        Output of :func:`zf3d.track2d.track`: ``frame, id, x, y, major, minor, angle,
        n_in_blob, coasting``, one row per fish and frame. Optionally ``id_guessed``
        (plain bool, no missing values): rows where the table's id is a guess (e.g. one
        detection standing for several fish); the filter's own link across a gap holding
        such a row of its id gets no ``pf_bonus``.
    params : dict, optional
        ``enabled`` (bool), ``max_gap_frames`` (int, frames), ``pf_bonus`` (nats),
        ``max_group`` (fish); see :data:`DEFAULTS`.
    dims : sequence of str
        Position columns: ``("x", "y")`` (px) for 2D tracks, ``("x", "y", "z")`` (mm) for
        3D ones.
    complete : bool
        The table has one row per fish and frame (2D tracks): a frame breaking that is an
        error. With False (3D tracks, which coast), gap rows go to the chains by distance
        alone and rows no chain can take are dropped.
    filtered : bool
        No position-noise term in a tracklet end's velocity (:func:`velocity_sigma` with
        ``sigma_p`` 0) and no undoing of one-frame exchanges. For 3D tracks from
        :func:`zf3d.fuse3d.link3d`: its points are triangulated measurements, not the
        Kalman filter's estimates, but with the term the demo's relink lost its two right
        changes (tracker seed 0, 3D IDF1 0.905 -> 0.832), and on degraded 3D-ZeF a noise
        of 0.5-2 mm changed the wrong links by at most 2 of 46.
    length_noise : tuple of float, optional
        The length term's noise model (:func:`link_costs`), in the units of ``major``.
    max_gap_distance : float
        With ``complete`` False: a row inside a relinked gap farther than this from the
        chain's interpolation (in the units of ``dims``) is no chain's and is dropped.

    Returns
    -------
    DataFrame
        The same rows (and columns) with ``id`` changed where the motion across a merge
        favours another continuation; the same set of ids. Rows are sorted by frame, id.
    """
    p = params_with_defaults(params)
    df = df.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)
    if not p["enabled"] or df.empty:
        return df
    lab = tracklet_labels(df)
    if lab.max(initial=-1) < 0:
        return df
    stats = motion_statistics(df, lab, dims)
    if not filtered:
        df, n_flicker = undo_flickers(df, stats["sigma_a"], dims)
        if n_flicker:
            log.info("stitch: %d one-frame exchanges of two fish undone", n_flicker)
            lab = tracklet_labels(df)
            stats = motion_statistics(df, lab, dims)
    tab = _tracklet_table(df, lab, dims)
    stats["velocity_noise"] = 0.0 if filtered else SIGMA_P_PX
    first_of_id = tab.groupby("id")["t0"].transform("min") == tab["t0"]
    last_of_id = tab.groupby("id")["t1"].transform("max") == tab["t1"]
    ends, starts = tab[~last_of_id], tab[~first_of_id]
    nxt = pd.Series(-1, index=tab.index)
    if len(ends):
        # After a merge of more than max_group fish the filter's decision stands: in a
        # shoal the motion before and after says less than the joint fit through it
        locked = None
        if p["max_group"] > 0:
            locked = gap_group(df, lab).loc[ends.index].to_numpy() > p["max_group"]
        bonus = np.full(len(ends), float(p["pf_bonus"]))
        if "id_guessed" in df:  # the filter's id was a guess in the gap: no evidence
            guessed = df["id_guessed"].to_numpy(bool).astype(np.int64)
            bonus[gap_group(df, lab, guessed).loc[ends.index].to_numpy() > 0] = 0.0
        cost = link_costs(
            ends,
            starts,
            stats,
            int(p["max_gap_frames"]),
            bonus,
            dims,
            locked,
            length_noise,
        )
        r, c = min_weight_full_bipartite_matching(cost.tocsr())
        nxt.loc[ends.index[r]] = starts.index[c]
        changed = int((ends["id"].to_numpy()[r] != starts["id"].to_numpy()[c]).sum())
        log.info(
            "stitch: %d tracklets, %d links, %d changed from the filter's "
            "(sigma_a %.2f /frame^2, max step %.1f /frame, in the table's units)",
            len(tab),
            len(ends),
            changed,
            stats["sigma_a"],
            stats["max_step"],
        )
    # chains: follow the links from each id's first tracklet; the chain keeps that id
    chain_of = pd.Series(-1, index=tab.index)
    chains: dict[int, list[int]] = {}
    for head in tab.index[first_of_id]:
        cid = int(tab.at[head, "id"])
        seq, k = [], head
        while k >= 0:
            seq.append(k)
            chain_of.at[k] = cid
            k = int(nxt.at[k])
        chains[cid] = seq
    new_id = np.full(len(df), -1, dtype=np.int64)
    inside = lab >= 0
    new_id[inside] = chain_of.to_numpy()[np.searchsorted(tab.index.to_numpy(), lab[inside])]
    new_id = _fill_gaps(df, lab, tab, chains, new_id, dims, complete, max_gap_distance)
    out = df.assign(id=new_id)[new_id >= 0]
    if len(out) < len(df):
        log.info("stitch: %d gap rows no chain could take were dropped", len(df) - len(out))
    return out.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)


def identity_decisions(df: pd.DataFrame, params: dict | None = None) -> pd.DataFrame:
    """How sure each identity decision of a 2D track table is, from the motion alone.

    At every tracklet boundary (a fish merged, coasted or was lost, then was alone again)
    the continuation the table chose (the same id's next tracklet) is compared with every
    other feasible continuation by the link cost of :func:`link_costs` (no ``pf_bonus``).

    Parameters
    ----------
    df : DataFrame
        ``frame, id, x, y, major, n_in_blob, coasting``, e.g. the output of :func:`stitch`.
    params : dict, optional
        ``max_gap_frames`` as in :data:`DEFAULTS`.

    Returns
    -------
    DataFrame
        One row per decision, by frame: ``frame`` (first frame of the continuation),
        ``id``, ``gap_frames``, ``cost`` (nats, of the chosen link), ``best_other`` (the
        cheapest other continuation, NaN if none), ``margin`` (``best_other - cost``;
        small or negative: the motion barely supports, or contradicts, the identity),
        ``n_alternatives``.
    """
    p = params_with_defaults(params)
    cols = ["frame", "id", "gap_frames", "cost", "best_other", "margin", "n_alternatives"]
    df = df.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)
    lab = tracklet_labels(df) if len(df) else np.zeros(0, dtype=np.int64)
    if lab.max(initial=-1) < 0:
        return pd.DataFrame({c: [] for c in cols})
    tab = _tracklet_table(df, lab)
    first_of_id = tab.groupby("id")["t0"].transform("min") == tab["t0"]
    last_of_id = tab.groupby("id")["t1"].transform("max") == tab["t1"]
    ends, starts = tab[~last_of_id], tab[~first_of_id]
    if not len(ends):
        return pd.DataFrame({c: [] for c in cols})
    stats = motion_statistics(df, lab)
    cost = link_costs(ends, starts, stats, int(p["max_gap_frames"]), 0.0).tocsr()
    # the chosen continuation of end i: the same id's next tracklet
    pos_s = {int(k): c for c, k in enumerate(starts.index.to_numpy())}
    rows = []
    for i, (k, fid) in enumerate(zip(ends.index.to_numpy(), ends["id"].to_numpy(), strict=True)):
        j = pos_s.get(int(k) + 1)
        if j is None or starts["id"].iat[j] != fid:
            continue
        lo, hi = cost.indptr[i], cost.indptr[i + 1]
        cand, val = cost.indices[lo:hi], cost.data[lo:hi]  # feasible links of end i
        alt = cand != j
        own = float(val[~alt][0])
        best = float(val[alt].min()) if alt.any() else np.nan
        rows.append(
            (
                int(starts["t0"].iat[j]),
                int(fid),
                int(starts["t0"].iat[j] - ends["t1"].iat[i]),
                own,
                best,
                best - own,
                int(alt.sum()),
            )
        )
    return pd.DataFrame(rows, columns=cols).sort_values(["frame", "id"]).reset_index(drop=True)


def _fill_gaps(
    df: pd.DataFrame,
    lab: np.ndarray,
    tab: pd.DataFrame,
    chains: dict[int, list[int]],
    new_id: np.ndarray,
    dims=DIMS,
    complete: bool = True,
    max_distance: float = np.inf,
) -> np.ndarray:
    """Give the rows outside tracklets to the chains outside tracklets, frame by frame.

    Where a chain's link is the filter's own (same id on both sides of the gap), and before
    its first or after its last tracklet, the chain keeps the filter's rows of that id. The
    rows left over go to the chains whose link was changed, by a Hungarian assignment on the
    distance to each chain's Hermite interpolation across its gap. With ``complete``
    False, a chain whose row is missing in a frame goes without, and rows left over after
    the assignment, or assigned farther than ``max_distance`` from the chain's
    interpolation, keep id -1 (dropped by the caller).
    """
    dims = list(dims)
    frames = df["frame"].to_numpy()
    f0, f1 = int(frames.min()), int(frames.max())
    n_t = f1 - f0 + 1
    ids = sorted(set(df["id"].unique()))
    claim = {}  # chain -> (n_t,) filter id whose rows it keeps; -1 interpolated; -2 in tracklet
    expected = {}  # chain -> (n_t, 2) interpolated position where claim == -1
    for cid in ids:
        c = np.full(n_t, cid, dtype=np.int64)
        e = np.full((n_t, len(dims)), np.nan)
        seq = chains.get(cid, [])
        if seq:
            rows = tab.loc[seq]
            c[: int(rows["t0"].iloc[0]) - f0] = int(rows["id"].iloc[0])
            c[int(rows["t1"].iloc[-1]) - f0 + 1 :] = int(rows["id"].iloc[-1])
            for a, b in zip(seq[:-1], seq[1:], strict=True):
                ta, tb = int(tab.at[a, "t1"]), int(tab.at[b, "t0"])
                if tb - ta < 2:
                    continue
                gap = slice(ta + 1 - f0, tb - f0)
                if b == a + 1 and tab.at[a, "id"] == tab.at[b, "id"]:  # the filter's link
                    c[gap] = int(tab.at[a, "id"])
                    continue
                c[gap] = -1
                e[gap] = _hermite(
                    tab.loc[a, [c + "1" for c in dims]].to_numpy(float),
                    tab.loc[a, ["v" + c + "1" for c in dims]].to_numpy(float),
                    tab.loc[b, [c + "0" for c in dims]].to_numpy(float),
                    tab.loc[b, ["v" + c + "0" for c in dims]].to_numpy(float),
                    ta,
                    tb,
                    np.arange(ta + 1, tb),
                )
            for t_a, t_b in zip(rows["t0"], rows["t1"], strict=True):
                c[int(t_a) - f0 : int(t_b) - f0 + 1] = -2
        claim[cid], expected[cid] = c, e
    free = np.flatnonzero(lab < 0)
    if not free.size:
        return new_id
    xy = df[dims].to_numpy(float)
    pf_id = df["id"].to_numpy()
    prev_row_id: dict[int, int] = {}
    for f, idx in pd.Series(free).groupby(frames[free]):
        rows = idx.to_numpy()
        row_of = {int(pf_id[r]): r for r in rows}
        k = f - f0
        keep = [(cid, claim[cid][k]) for cid in ids if claim[cid][k] >= 0]
        interp = [cid for cid in ids if claim[cid][k] == -1]
        used = set()
        for cid, src in keep:
            r = row_of.get(int(src))
            if r is None or r in used:
                if not complete:
                    continue  # the fish has no measurement in this frame
                raise Zf3dError(
                    f"stitch: frame {f}: no free row of id {src} for chain {cid} (the table "
                    "must have one row per fish and frame)"
                )
            new_id[r] = cid
            used.add(r)
        left = np.array([r for r in rows if r not in used], dtype=np.int64)
        if complete and left.size != len(interp):
            raise Zf3dError(
                f"stitch: frame {f} has {left.size} rows for {len(interp)} relinked chains "
                "(the table must have one row per fish and frame)"
            )
        if not interp or not left.size:
            continue
        ex = np.stack([expected[cid][k] for cid in interp])
        dist = np.linalg.norm(xy[left][None, :, :] - ex[:, None, :], axis=-1)
        same = np.array([[prev_row_id.get(cid) == pf_id[r] for r in left] for cid in interp])
        ci, ri = linear_sum_assignment(dist - CONTINUITY_PX * same)
        for a, b in zip(ci, ri, strict=True):
            if not complete and dist[a, b] > max_distance:
                continue  # another fish's row: the chain goes without
            new_id[left[b]] = interp[a]
            prev_row_id[interp[a]] = int(pf_id[left[b]])
    return new_id


def join_chunks(chunks: list[pd.DataFrame]) -> pd.DataFrame:
    """Join the tracks of overlapping chunks of one video into one table.

    Consecutive chunks must share some frames. In each overlap the next chunk's ids are
    matched to the previous chunk's by a Hungarian assignment on their mean distance over
    the later half of the shared frames. Where the two chunks agree on a frame (every fish
    within :data:`AGREE_PX`), the next chunk's filter has converged to the previous one's
    (see :class:`zf3d.track2d.ParticleTracker`) and the cut is the latest such frame (the
    next chunk has then had the longest to converge, also in what its output does not
    show): the joined table is what one unchunked run gives. Otherwise (logged as a
    warning) the cut is the shared frame where most fish are alone in their blob in both
    chunks (nearest the middle of the overlap on a tie), so it rarely falls inside a merge.
    The first chunk's ids are kept.

    Parameters
    ----------
    chunks : list of DataFrame
        Tables as from :func:`zf3d.track2d.track`, in video order, with global frame numbers
        and the same ids (0..n-1) in each.

    Returns
    -------
    DataFrame
        One table, sorted by frame, id.

    Raises
    ------
    Zf3dError
        Two consecutive chunks share no frame.
    """
    if not chunks:
        raise Zf3dError("join_chunks: no chunks")
    out = []
    prev, lo = chunks[0], -np.inf  # the previous chunk (ids mapped) and its first frame used
    for k, nxt in enumerate(chunks[1:], start=1):
        full_a = prev.groupby("frame").size()
        full_b = nxt.groupby("frame").size()
        shared = np.intersect1d(
            full_a.index[full_a == prev["id"].nunique()],
            full_b.index[full_b == nxt["id"].nunique()],
        )
        shared = shared[shared > lo]  # the cut must come after the previous one
        if shared.size == 0:
            raise Zf3dError(f"join_chunks: chunks {k - 1} and {k} share no frame")
        a = prev[prev["frame"].isin(shared)].sort_values(["frame", "id"])
        b = nxt[nxt["frame"].isin(shared)].sort_values(["frame", "id"])
        ids_a, ids_b = np.unique(a["id"]), np.unique(b["id"])
        pa = a[["x", "y"]].to_numpy(float).reshape(shared.size, ids_a.size, 2)
        pb = b[["x", "y"]].to_numpy(float).reshape(shared.size, ids_b.size, 2)
        dist = np.linalg.norm(pa[:, :, None] - pb[:, None, :], axis=-1)  # (frames, a, b)
        ra, cb = linear_sum_assignment(dist[shared.size // 2 :].mean(axis=0))
        mapping = dict(zip(ids_b[cb].tolist(), ids_a[ra].tolist(), strict=True))
        agree = dist[:, ra, cb].max(axis=1) <= AGREE_PX  # (frames,) every fish agrees
        if agree.any():
            # the latest agreeing frame: the next chunk has had the longest to converge
            cut = int(shared[np.flatnonzero(agree)[-1]])
            run = int(np.argmin(agree[::-1])) if not agree.all() else agree.size
            log.info(
                "join_chunks: chunk %d agrees with chunk %d on %d of %d shared frames "
                "(the last %d); joined at frame %d",
                k,
                k - 1,
                int(agree.sum()),
                shared.size,
                run,
                cut,
            )
        else:
            conf = confident(a).reshape(shared.size, -1).sum(1) + confident(b).reshape(
                shared.size, -1
            ).sum(1)
            best = np.flatnonzero(conf == conf.max())
            cut = int(shared[best[np.argmin(np.abs(best - shared.size // 2))]])
            log.warning(
                "join_chunks: chunks %d and %d never agree in their %d shared frames (the "
                "fish are never all apart there; a longer track2d.chunk_overlap helps); "
                "joined at frame %d, where the result may differ from an unchunked run",
                k - 1,
                k,
                shared.size,
                cut,
            )
        out.append(prev[(prev["frame"] >= lo) & (prev["frame"] < cut)])
        prev, lo = nxt.assign(id=nxt["id"].map(mapping).to_numpy()), cut
    out.append(prev[prev["frame"] >= lo])
    df = pd.concat(out, ignore_index=True)
    return df.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)

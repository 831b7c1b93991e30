"""Fuse the 2D tracks of several views into 3D tracks.

The 2D tracker gives, per view and frame, one candidate per fish (fish sharing a blob
keep separate particle-filter estimates). Identities live in 3D:

1. :func:`associate` pairs the candidates of the first view with those of each other view
   by the distance between their back-projected rays (mm, gated), by linear assignment.
   It starts 3D tracks and re-acquires lost ones.
2. :func:`link3d` is the joint linker on 3D tracks, frame by frame: each of the
   ``n_fish`` tracks predicts its position (constant velocity), the prediction is
   projected into every view, and tracks are assigned to each view's candidates by
   ``scipy.optimize.linear_sum_assignment`` on the pixel distance (the best of all ``m!``
   identity hypotheses), with a bonus for the candidate that continues the track's 2D
   identity. Hypotheses that continue a 2D identity where the fish is alone in its blob
   (now and at the track's last frame) get ``isolated_continuity`` off their cost: 2D
   identities only swap in merges. Optionally (``merged_continuity``), where the fish is
   merged in every view, so do those that continue the 2D identity of the view with the
   smallest merge (two fish). A track's candidates are then triangulated by
   :func:`weighted_points`. A pairing that does not reproject consistently is rejected and
   the track coasts: where every candidate of a pairing is alone in its blob, a
   reprojection error beyond ``pairing_gate`` times the recording's typical one
   (:func:`pairing_sigma`) means the views see two different fish (a ghost pairing). An
   unlinked detection (external detections carry no 2D identity) may
   explain several tracks, as one detection standing for merged fish (``shared``); a
   track left next to another without a measurement of its own is a *shadow* and
   re-starts on a pairing no track explains (``shadow_mm``).
3. :func:`repair_pairings` undoes, offline, the 2D identity swaps of one view that
   link3d carried into its pairings where fish only passed each other in that view's
   image (the triangulation residual after the encounter tells).
4. :func:`relink` re-decides identities across interactions offline (the 3D analogue of
   :func:`zf3d.stitch.stitch`), then :func:`fuse` smooths every track with
   :func:`zf3d.smooth.smooth_track`.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from tqdm import tqdm

from zf3d.camera import CameraGroup, closest_point_to_rays, ray_distance, triangulate_rays
from zf3d.errors import Zf3dError
from zf3d.io.tables import COV_COLUMNS, covariance_columns, covariance_matrices
from zf3d.kalman import CVKalman, fit_noise
from zf3d.progress import progress

log = logging.getLogger(__name__)

METHODS = ("auto", "link", "track3d")

DEFAULTS = {
    "method": "auto",
    "track3d": {},
    "gate_mm": 5.0,
    "link_gate_px": 30.0,
    "continuity_bonus_px": 0.0,
    "isolated_continuity": 5.0,
    "merged_continuity": 0.0,
    "relink": True,
    "reproj_gate_px": 12.0,
    "pairing_gate": 3.0,
    "repair_px": 20.0,
    "repair_margin": 10.0,
    "max_gap_frames": 15,
    "innovation_gate": 25.0,
    "single_view": "auto",
    "max_speed_mm_s": 200.0,
    "sigma_isolated_px": 1.0,
    "sigma_merged_px": 8.0,
    "share_penalty_px": 10.0,
    "shadow_mm": 10.0,
    "appearance": True,
    "smoother": {
        "enabled": True,
        "measurement_sigma_mm": 1.0,
        "accel_sigma_mm_s2": 3000.0,
        "fit_noise": True,
        "shared_scale": 16.0,
        "joint": True,
        "robust": "huber",
        "robust_k": 1.345,
        "fixed_lag_s": 0.0,
    },
}
_BIG = 1e6
MERGED_CONTINUITY_FISH = 2  # merged_continuity: the smallest merge holds at most this many fish
REPAIR_WINDOW = 90  # repair_pairings: frames after an encounter that decide a swap
MAX_SHARE = 4  # most tracks one unlinked detection may explain (bounds the assignment size)
LENGTH_BLOCK_S = 1.5  # body_lengths: the steadiness is measured in blocks this long, s
LENGTH_MAX_SPREAD = 0.1  # body_lengths: a view whose lengths vary more (relative) is not used
# body_lengths: a length this far (relative) from the view's median is not used: two
# overlapping fish seen as one (long set, seed 1: 3D IDF1 0.659 -> 0.739; +-30 %: no change)
LENGTH_MAX_DEVIATION = 0.2
# relink's length term: a tracklet's median length is off by LENGTH_SIGMA_MM however long
# it is, plus LENGTH_SIGMA_FRAME_MM / sqrt(its lengths) (tracklet medians of one fish
# differ by 0.23 mm MAD, heavy-tailed; fitted on the stereo A/B sets, docs/benchmarks.md)
LENGTH_SIGMA_MM = 0.3
LENGTH_SIGMA_FRAME_MM = 1.0
# relink: a row inside a relinked interaction more than a body length from the chain's
# interpolation is another fish's, not the chain's (10-fish, 1800-frame recording through
# the workflow: 3D switches 34 / 60 / 31 -> 29 / 48 / 28, IDF1 within 0.001, MOTA 0.009)
RELINK_GAP_ROW_MM = 30.0
RELINK_TRIM_FRAMES = 3  # relink: frames at each end of a run alone that do not count as alone
# ... the same for unlinked candidates, whose runs alone start 10 mm from the other fish
# already (3D-ZeF degraded, 2 sequences x 3 degradation seeds: wrong links 66 -> 46 of
# 1089 -> 717, 2 / 3 frames: 56 / 62; sequence 01's mean IDF1 0.587 -> 0.750)
RELINK_TRIM_FRAMES_UNLINKED = 1
LENGTH_MIN_ROWS = 50  # body_lengths: a view needs this many lengths to be judged
LENGTH_DIR_S = 0.1  # body_lengths: the body's direction from the motion over +- this, s
LENGTH_MIN_SPEED_MM_S = 15.0  # ... where the fish swam at least this fast, mm/s
LENGTH_MIN_FORESHORTENING = 0.7  # ... and the body is seen at least this side-on (sin)
RAY_MAX_SHARE = 3  # smoother: a shared detection's ray ties at most this many fish
SINGLE_VIEW_ALONG_MM = 100.0  # std along the ray of a single-view measurement: uninformative


def with_defaults(params: dict | None) -> dict:
    """``params`` completed with :data:`DEFAULTS` (one level deep for ``smoother``)."""
    p = {**DEFAULTS, **(params or {})}
    p["smoother"] = {**DEFAULTS["smoother"], **((params or {}).get("smoother") or {})}
    return p


class _View:
    """One view's candidates as dense arrays over frames.

    Attributes
    ----------
    xy : ndarray, shape (n_frames, n_ids, 2)
        px, NaN where an id has no row in a frame.
    merged : ndarray, shape (n_frames, n_ids), bool
        The candidate shares its blob with another fish (``n_in_blob > 1``).
    nib : ndarray, shape (n_frames, n_ids), int
        ``n_in_blob`` (1 without that column).
    counted : bool
        The tracks have ``n_in_blob``: ``nib == 1`` is a fish known to be alone in its blob.
    ids : ndarray, shape (n_ids,)
        The 2D ids, in column order.
    """

    def __init__(self, tracks: pd.DataFrame, frames: np.ndarray) -> None:
        fpos = {f: r for r, f in enumerate(frames)}
        rows = tracks[tracks["frame"].isin(fpos)]
        # Unlinked candidates (id -1, e.g. external detections) take one column per rank
        # within their frame and carry no 2D identity (``linked`` False).
        self.linked = bool((rows["id"] >= 0).all())
        if self.linked:
            self.ids = np.sort(rows["id"].unique())
            col = {i: c for c, i in enumerate(self.ids)}
            c = rows["id"].map(col).to_numpy()
        else:
            c = rows.groupby("frame").cumcount().to_numpy()
            self.ids = np.full(int(c.max()) + 1 if len(c) else 0, -1)
        self.xy = np.full((len(frames), len(self.ids), 2), np.nan)
        self.merged = np.zeros((len(frames), len(self.ids)), bool)
        self.nib = np.ones((len(frames), len(self.ids)), np.int64)
        r = rows["frame"].map(fpos).to_numpy()
        self.xy[r, c] = rows[["x", "y"]].to_numpy(float)
        self.counted = "n_in_blob" in rows.columns
        if self.counted:
            self.merged[r, c] = rows["n_in_blob"].to_numpy() > 1
            self.nib[r, c] = rows["n_in_blob"].to_numpy()


def weighted_points(
    group: CameraGroup, pix: np.ndarray, merged: np.ndarray, params: dict
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate, weighting each view by how well it locates the fish.

    A fish alone in its blob is located to about ``sigma_isolated_px``, one sharing a blob
    only to ``sigma_merged_px``; each ray's weight is the inverse square of that uncertainty
    at the point's depth (mm), so a fish merged in one view but isolated in another is
    placed by the view that sees it clearly.

    Parameters
    ----------
    group : CameraGroup
    pix : ndarray, shape (n_cams, n, 2)
        px, NaN where a view has no candidate.
    merged : ndarray, shape (n_cams, n), bool
    params : dict
        ``sigma_isolated_px``, ``sigma_merged_px``.

    Returns
    -------
    points : ndarray, shape (n, 3)
        mm (NaN with fewer than two views).
    cov : ndarray, shape (n, 3, 3)
        mm^2.
    reproj : ndarray, shape (n_cams, n)
        Reprojection error per view, px.
    """
    sig_px = np.where(merged, params["sigma_merged_px"], params["sigma_isolated_px"])
    o, d = group.rays(pix)
    first = closest_point_to_rays(o, d)
    # Distance from the optical centre (a refracted ray starts at the interface instead).
    centres = np.stack([c.center for c in group.cameras])
    depth = np.linalg.norm(first[None] - centres[:, None, :], axis=-1)
    focal = np.array([c.K[0, 0] for c in group.cameras])[:, None]
    pts, cov = triangulate_rays(o, d, sig_px * np.maximum(depth, 1.0) / focal)
    return pts, cov, group.reprojection_error(pts, pix)


def associate(group: CameraGroup, xy: list[np.ndarray], gate_mm: float) -> np.ndarray:
    """Pair one frame's candidates across views by back-projected ray distance.

    Parameters
    ----------
    group : CameraGroup
        Cameras in view order; the first view is the reference.
    xy : list of ndarray, each (n_cand_v, 2)
        Candidates per view, px (NaN rows are ignored).
    gate_mm : float
        Largest ray-to-ray distance of a pair, mm.

    Returns
    -------
    ndarray, shape (n_pairs, n_cams), int
        Candidate index per view for every reference candidate that found a partner in
        at least one other view (-1 where a view has none).
    """
    o_r, d_r = group.cameras[0].rays(np.reshape(xy[0], (-1, 2)))
    pairs = np.full((len(xy[0]), len(group)), -1)
    pairs[:, 0] = np.arange(len(xy[0]))
    for v in range(1, len(group)):
        if not len(xy[v]) or not len(xy[0]):
            continue
        o_v, d_v = group.cameras[v].rays(xy[v])
        dist = ray_distance(o_r[:, None], d_r[:, None], o_v[None], d_v[None])
        cost = np.where(np.isfinite(dist) & (dist <= gate_mm), dist, _BIG)
        r, c = linear_sum_assignment(cost)
        keep = cost[r, c] < _BIG
        pairs[r[keep], v] = c[keep]
    return pairs[(pairs[:, 1:] >= 0).any(axis=1)]


def _ray_measurement(
    cam, px: np.ndarray, merged: bool, pred: np.ndarray, p: dict
) -> tuple[np.ndarray, np.ndarray]:
    """A single view's observation as a 3D Gaussian: its ray, linearised at ``pred``.

    The point is the ray's closest point to the prediction; the covariance is tight across
    the ray (the 2D uncertainty at that depth) and uninformative along it.
    """
    o, d = cam.rays(px[None])
    o, d = o[0], d[0]
    along = max(float((pred - o) @ d), 0.0)
    depth = max(float(np.linalg.norm(pred - cam.center)), 1.0)
    sig = (p["sigma_merged_px"] if merged else p["sigma_isolated_px"]) * depth / cam.K[0, 0]
    dd = np.outer(d, d)
    return o + along * d, sig**2 * (np.eye(3) - dd) + SINGLE_VIEW_ALONG_MM**2 * dd


def _candidates(
    views: list[_View], fi: int, cand: np.ndarray, cap: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n_cams, n, 2) and merged flags (n_cams, n) of candidate columns (n, n_cams).

    A candidate is merged when its blob holds several fish, or when it may explain several
    tracks (``cap`` > 1, per view and candidate).
    """
    V, n = len(views), len(cand)
    pix = np.full((V, n, 2), np.nan)
    mer = np.zeros((V, n), bool)
    for v, vw in enumerate(views):
        has = cand[:, v] >= 0
        pix[v, has] = vw.xy[fi, cand[has, v]]
        mer[v, has] = vw.merged[fi, cand[has, v]] | (cap[v][cand[has, v]] > 1)
    return pix, mer


def _assign_shared(cost: np.ndarray, capacity: int, p: dict) -> np.ndarray:
    """Tracks to candidates, each candidate taking up to ``capacity`` tracks.

    Linear assignment on the candidate columns repeated ``capacity`` times; every repeat
    beyond the first costs ``share_penalty_px`` more, so tracks share a candidate only
    when no separate one fits nearly as well (one detection standing for merged fish).

    Parameters
    ----------
    cost : ndarray, shape (n_tracks, n_cand)
        px, ``_BIG`` outside the gate.
    capacity : int
    p : dict
        ``share_penalty_px``.

    Returns
    -------
    ndarray, shape (n_tracks,), int
        Candidate per track, -1 for none.
    """
    n_t, n_c = cost.shape
    out = np.full(n_t, -1)
    if not n_t or not n_c:
        return out
    reps = [cost] + [
        np.where(cost < _BIG, cost + p["share_penalty_px"], _BIG) for _ in range(capacity - 1)
    ]
    r, c = linear_sum_assignment(np.concatenate(reps, axis=1))
    keep = np.concatenate(reps, axis=1)[r, c] < _BIG
    out[r[keep]] = c[keep] % n_c
    return out


def pairing_sigma(
    group: CameraGroup, views: list[_View], params: dict, max_frames: int = 300
) -> float:
    """Typical reprojection error of the cross-view pairings of fish alone in their blobs.

    Over up to ``max_frames`` evenly spaced frames, the candidates that are alone in their
    blob in every view are paired by ray distance (:func:`associate`, ``gate_mm``) and
    triangulated (:func:`weighted_points`). With two views the residual of a triangulated
    point has one degree of freedom (across the epipolar lines), so each view's
    reprojection error is half-normal: its median divided by 0.674 is the residual's std.
    (1 / sqrt(2) times the 2D noise std of each view, e.g. 2.1 px for 3 px of noise; with
    more views the errors spread in 2D and this overestimates, i.e. gates loosely.) It
    holds what a calibration and the blob centres make of one fish seen from two sides.

    Parameters
    ----------
    group : CameraGroup
    views : list of _View
        The views' candidates (2D tracks with ``n_in_blob``: a fish is alone where it is
        1), in camera order.
    params : dict
        ``gate_mm``, ``sigma_isolated_px`` (the floor), ``sigma_merged_px``.
    max_frames : int

    Returns
    -------
    float
        px, at least ``sigma_isolated_px`` (which it is with fewer than 20 errors to go by).
    """
    floor_px = float(params["sigma_isolated_px"])
    n_frames = views[0].xy.shape[0] if views else 0
    errs = []
    for fi in range(0, n_frames, max(1, -(-n_frames // max_frames))):
        xy = []
        for vw in views:
            alone = np.isfinite(vw.xy[fi]).all(axis=1) & (vw.nib[fi] == 1)
            xy.append(vw.xy[fi][alone])
        if any(len(c) == 0 for c in xy):
            continue
        pairs = associate(group, xy, params["gate_mm"])
        pairs = pairs[(pairs >= 0).all(axis=1)]
        if len(pairs):
            pix = np.stack([c[pairs[:, v]] for v, c in enumerate(xy)])
            _, _, rep = weighted_points(group, pix, np.zeros(pix.shape[:2], bool), params)
            errs.append(rep.ravel())
    e = np.concatenate(errs) if errs else np.zeros(0)
    e = e[np.isfinite(e)]
    if e.size < 20:
        return floor_px
    return max(floor_px, float(np.median(e)) / 0.674)


def link3d(
    group: CameraGroup,
    tracks: dict[str, pd.DataFrame],
    n_fish: int,
    fps: float,
    params: dict | None = None,
) -> pd.DataFrame:
    """Joint linker on 3D tracks: exactly ``n_fish`` identities through all frames.

    Every track has a constant-velocity Kalman filter. Per frame, its prediction is
    projected into each view and the tracks are assigned to the view's candidates by
    linear assignment on the pixel distance (the best of all ``m!`` identity hypotheses),
    with a bonus for the candidate that continues the track's 2D identity in that view.
    The assigned candidates are triangulated (:func:`weighted_points`) and the point is
    accepted when it agrees with the prediction (innovation below ``innovation_gate``);
    otherwise (``single_view``: ``auto`` for views of detections without 2D identities,
    or true / false for every view) the single view that agrees best gives a ray
    measurement, from a candidate no other track explains, so one view that lost a fish
    does not stop the track. Tracks without a measurement for
    ``max_gap_frames`` are lost and re-start from the pairings of the candidates left over
    (:func:`associate`).

    Parameters
    ----------
    group : CameraGroup
        Cameras in view order.
    tracks : dict of str to DataFrame
        2D tracks per view (``frame, id, x, y`` px, optionally ``n_in_blob``).
    n_fish : int
        Number of 3D identities (never exceeded).
    fps : float
        Frame rate, 1/s (scales the motion model).
    params : dict
        The ``fuse3d`` section (see :data:`DEFAULTS`).

    Returns
    -------
    DataFrame
        The accepted measurement per frame and 3D id: ``frame, id, x, y, z`` (mm),
        ``cov_xx ... cov_zz`` (mm^2), ``n_views`` (1 = a ray measurement), ``reproj_px``
        (mean over the views used), ``shared`` (one of its candidates explains another track
        in that frame: merged fish), ``id_<view>`` (2D id used in each view, -1 if none),
        ``u_<view>, v_<view>`` (the candidate's pixel in each view, px, NaN if none).
    """
    p = with_defaults(params)
    names = group.names
    V = len(names)
    frames = np.unique(np.concatenate([tracks[v]["frame"].to_numpy() for v in names]))
    views = [_View(tracks[v], frames) for v in names]
    # Motion model per frame: acceleration std in mm/frame^2, q = sigma^2 * dt (dt = 1).
    kf = CVKalman(n_fish, (p["smoother"]["accel_sigma_mm_s2"] / fps**2) ** 2)
    vel_sigma = p["max_speed_mm_s"] / fps
    last = np.full(n_fish, -(10**9))
    last_cand = np.full((n_fish, V), -1)
    rows: dict[str, list] = {k: [] for k in ("frame", "id", "z", "R", "reproj", "cand")}

    stored: dict[int, int] = {}  # this frame's row per track

    def store(f, k, z, R, reproj, cand):
        at = stored.get(k)
        for key, val in zip(rows, (f, k, z, R, reproj, cand), strict=True):
            if at is None:
                rows[key].append(val)
            else:  # a shadow restarted elsewhere replaces its measurement
                rows[key][at] = val
        if at is None:
            stored[k] = len(rows["frame"]) - 1

    # Rays from detections (auto): where a fish is missing in one view, its detection in
    # the other is its own. Not from 2D tracks, which hold every fish in every view: there
    # the views disagree because one swapped, and a ray follows either side (the long
    # synthetic recording, 12 runs: 3D IDF1 -0.021)
    sv = p["single_view"]
    if sv not in (True, False, "auto"):
        raise Zf3dError(f"fuse3d.single_view: {sv!r}; use auto, true or false")
    ray_views = np.array([sv is True or (sv == "auto" and not vw.linked) for vw in views])
    # the pairing gate needs to know which fish are alone: linked 2D tracks with blob counts
    gate_pairs = p["pairing_gate"] > 0 and all(vw.linked and vw.counted for vw in views)
    if gate_pairs:
        resid_sigma = pairing_sigma(group, views, p)
        log.info(
            "link3d: pairings of fish alone in their blobs reproject to %.2f px (std); "
            "gate %.1f px",
            resid_sigma,
            p["pairing_gate"] * resid_sigma,
        )
    for fi, f in enumerate(progress(frames, len(frames), "link3d", log)):
        active = np.flatnonzero((fi - last) <= p["max_gap_frames"])
        stored.clear()
        used = [np.zeros(vw.xy.shape[1], int) for vw in views]
        cap = [np.ones(vw.xy.shape[1], int) for vw in views]  # tracks a candidate may explain
        if active.size:
            kf.predict(active)
            pred = kf.x[active, :3]
            assign = np.full((active.size, V), -1)
            for v, vw in enumerate(views):
                cand = vw.xy[fi]
                ok = np.isfinite(cand).all(axis=1)
                if not ok.any():
                    continue
                d = np.linalg.norm(group.cameras[v].project(pred)[:, None] - cand[None], axis=-1)
                same = last_cand[active, v][:, None] == np.arange(len(cand))[None]
                cost = d - p["continuity_bonus_px"] * (same & vw.linked)
                cost = np.where(np.isfinite(d) & (d <= p["link_gate_px"]), cost, _BIG)
                cap_v = 1 if vw.linked else min(active.size, MAX_SHARE)
                assign[:, v] = _assign_shared(cost, cap_v, p)
            # An unlinked candidate taken by several tracks stands for fish merged into one
            # detection: it may explain all of them, located only to sigma_merged_px.
            for v, vw in enumerate(views):
                if not vw.linked:
                    cnt = np.bincount(assign[:, v][assign[:, v] >= 0], minlength=len(cap[v]))
                    cap[v] = np.maximum(cnt, 1)
            pix, mer = _candidates(views, fi, assign, cap)
            own_pts, own_cov, own_rep = weighted_points(group, pix, mer, p)
            # Hypotheses: each track's own projection-based pick, plus every cross-view
            # pairing by ray distance (:func:`associate`) of this frame's candidates. Tracks
            # take hypotheses by linear assignment on the innovation (Mahalanobis distance to
            # their prediction): the best joint identity hypothesis, in 3D.
            valid = [np.flatnonzero(np.isfinite(vw.xy[fi]).all(axis=1)) for vw in views]
            pairs = associate(
                group, [vw.xy[fi, valid[v]] for v, vw in enumerate(views)], p["gate_mm"]
            )
            pair_cand = (
                np.stack(
                    [
                        np.where(pairs[:, v] >= 0, valid[v][np.maximum(pairs[:, v], 0)], -1)
                        for v in range(V)
                    ],
                    axis=1,
                )
                if len(pairs)
                else np.zeros((0, V), int)
            )
            ppix, pmer = _candidates(views, fi, pair_cand, cap)
            pair_pts, pair_cov, pair_rep = weighted_points(group, ppix, pmer, p)
            hyp_cand = np.concatenate([assign, pair_cand])
            hyp_pts = np.concatenate([own_pts, pair_pts])
            hyp_cov = np.concatenate([own_cov, pair_cov])
            hyp_rep = np.concatenate([own_rep, pair_rep], axis=1)
            g2 = kf.innovations(active, hyp_pts, hyp_cov)  # (A, H)
            ok = (
                np.isfinite(g2) & (g2 <= p["innovation_gate"]) & ((hyp_cand >= 0).sum(1) >= 2)[None]
            )
            if gate_pairs:
                # A pairing of candidates that are all alone in their blobs should reproject
                # like any one fish; far beyond, the views see two fish (a ghost pairing,
                # which the innovation alone lets through when the prediction sits between
                # them). Unlinked detections carry no blob count, so no such test.
                alone = np.ones(len(hyp_cand), bool)
                for v, vw in enumerate(views):
                    hc = hyp_cand[:, v]
                    alone &= (hc < 0) | (vw.nib[fi, np.maximum(hc, 0)] == 1)
                far = np.nan_to_num(hyp_rep, nan=0.0) > p["pairing_gate"] * resid_sigma
                ok &= ~(alone & far.any(axis=0))[None, :]
            cost = np.where(ok, g2, _BIG)
            if fi > 0:
                # A candidate alone in its blob now and at the track's last frame keeps its
                # 2D identity reliably (2D swaps happen in merges): favour hypotheses that
                # continue it, per view. Where the fish is merged in every view, the view
                # with the smallest merge (at most MERGED_CONTINUITY_FISH fish) is the one
                # whose 2D tracker had the fewest fish to keep apart: optionally favour it.
                nib_h = np.stack(
                    [
                        np.where(hc >= 0, vw.nib[fi, np.maximum(hc, 0)], _BIG)
                        for hc, vw in zip(hyp_cand.T, views, strict=True)
                    ],
                    axis=1,
                )
                fewest = nib_h.min(axis=1)
                for v, vw in enumerate(views):
                    if not vw.linked:
                        continue
                    hc = hyp_cand[:, v]
                    lc = last_cand[active, v]
                    same = hc[None, :] == lc[:, None]
                    iso_now = (hc >= 0) & ~vw.merged[fi, np.maximum(hc, 0)]
                    iso_then = (lc >= 0) & ~vw.merged[fi - 1, np.maximum(lc, 0)]
                    cont = same & iso_now[None, :] & iso_then[:, None]
                    cost = np.where(ok & cont, cost - p["isolated_continuity"], cost)
                    small_now = (nib_h[:, v] == fewest) & (fewest > 1)
                    small_now &= fewest <= MERGED_CONTINUITY_FISH
                    small_then = (lc >= 0) & (
                        vw.nib[fi - 1, np.maximum(lc, 0)] <= MERGED_CONTINUITY_FISH
                    )
                    cont = same & small_now[None, :] & small_then[:, None]
                    cost = np.where(ok & cont, cost - p["merged_continuity"], cost)
            r, c = linear_sum_assignment(cost)
            keep = cost[r, c] < _BIG
            order = np.argsort(cost[r[keep], c[keep]])
            updated = np.zeros(active.size, bool)
            all_shared = np.zeros(active.size, bool)
            for a, h in zip(r[keep][order], c[keep][order], strict=True):
                cand = hyp_cand[h]
                vs = np.flatnonzero(cand >= 0)
                if any(used[v][cand[v]] >= cap[v][cand[v]] for v in vs):
                    continue  # better-fitting tracks already explain one of its candidates
                # Every view shared (fish merged in all views): allowed, but the track
                # counts as a shadow below, in case it is a duplicate of the other.
                all_shared[a] = all(used[v][cand[v]] for v in vs)
                k = active[a]
                kf.update(k, hyp_pts[h], hyp_cov[h])
                last[k], last_cand[k] = fi, cand
                for v in np.flatnonzero(cand >= 0):
                    used[v][cand[v]] += 1
                updated[a] = True
                store(
                    int(f), int(k), hyp_pts[h], hyp_cov[h], float(np.nanmean(hyp_rep[:, h])), cand
                )
            if any(ray_views):  # one view alone (a ray) for tracks the pairs did not fit
                rays = {}  # (track index, view): (innovation, z, R)
                for a in np.flatnonzero(~updated):
                    for v in np.flatnonzero((assign[a] >= 0) & ray_views):
                        if used[v][assign[a, v]]:
                            # a detection another track explains: along its ray, the track
                            # drifts to wherever the motion puts it (3D-ZeF 02, seed 2: 78 mm)
                            continue
                        z, R = _ray_measurement(
                            group.cameras[v], pix[v, a], mer[v, a], kf.x[active[a], :3], p
                        )
                        g = kf.innovation(active[a], z, R)
                        if g <= p["innovation_gate"]:
                            rays[a, v] = (g, z, R)
                # tracks that want one detection take the rays by assignment on the innovation
                tr = sorted({a for a, _ in rays})
                keys = sorted({(v, assign[a, v]) for a, v in rays})
                cost = np.full((len(tr), len(keys)), _BIG)
                for (a, v), (g, _, _) in rays.items():
                    cost[tr.index(a), keys.index((v, assign[a, v]))] = g
                for i, j in zip(*linear_sum_assignment(cost), strict=True):
                    if cost[i, j] >= _BIG:
                        continue
                    a, (v, c) = tr[i], keys[j]
                    _, z, R = rays[a, v]
                    k, cand = active[a], np.full(V, -1)
                    cand[v] = c
                    kf.update(k, z, R)
                    last[k], last_cand[k] = fi, cand
                    used[v][c] += 1
                    updated[a] = True
                    store(int(f), int(k), z, R, 0.0, cand)
        # Lost (or not yet started) tracks take the pairings of the candidates left over, and
        # so do shadows: tracks left without a measurement next to a track that got one
        # (two tracks on one fish, alternating over its detections, while another fish
        # goes untracked).
        lost = np.setdiff1d(np.arange(n_fish), active)
        shadows = np.zeros(0, int)
        done = np.zeros((0, 3))
        if active.size and p["shadow_mm"] > 0:
            own = updated & ~all_shared
            maybe = ~own
            if own.any() and maybe.any():
                done = kf.x[active[own], :3]
                near = np.linalg.norm(kf.x[active[maybe], None, :3] - done[None], axis=-1)
                shadows = active[maybe][near.min(axis=1) < p["shadow_mm"]]
        lost = np.union1d(lost, shadows)
        if lost.size:
            free = [
                np.flatnonzero((used[v] == 0) & np.isfinite(vw.xy[fi]).all(axis=1))
                for v, vw in enumerate(views)
            ]
            pairs = associate(
                group, [vw.xy[fi, free[v]] for v, vw in enumerate(views)], p["gate_mm"]
            )
            if len(pairs):
                cand = np.stack(
                    [
                        np.where(pairs[:, v] >= 0, free[v][np.maximum(pairs[:, v], 0)], -1)
                        for v in range(V)
                    ],
                    axis=1,
                )
                pix, mer = _candidates(views, fi, cand, cap)
                pts, cov, rep = weighted_points(group, pix, mer, p)
                good = np.flatnonzero(
                    np.isfinite(pts).all(axis=1)
                    & (np.nan_to_num(rep, nan=0.0) <= p["reproj_gate_px"]).all(axis=0)
                )
                if good.size:
                    # Lost tracks take the nearest new points (never-started ones: any);
                    # shadows only points away from every updated track (not duplicates).
                    lastpos = kf.x[lost, :3]
                    dist = np.linalg.norm(lastpos[:, None] - pts[good][None], axis=-1)
                    dist = np.where(np.isfinite(dist), dist, 0.0)  # never started: any point
                    if shadows.size:
                        dup = np.linalg.norm(pts[good][:, None] - done[None], axis=-1)
                        dup = dup.min(axis=1) < p["shadow_mm"]
                        dist[np.isin(lost, shadows)[:, None] & dup[None]] = _BIG
                    r, c = linear_sum_assignment(dist)
                    keep = dist[r, c] < _BIG
                    for t, g in zip(lost[r[keep]], good[c[keep]], strict=True):
                        kf.start(t, pts[g], cov[g], vel_sigma)
                        last[t], last_cand[t] = fi, cand[g]
                        store(int(f), int(t), pts[g], cov[g], float(np.nanmean(rep[:, g])), cand[g])
    if not rows["frame"]:
        raise Zf3dError(
            f"fuse3d: no cross-view pairing within gate_mm={p['gate_mm']} mm in any frame; "
            "check the calibration or raise fuse3d.gate_mm"
        )
    cov = np.stack(rows["R"])
    cand = np.stack(rows["cand"])
    out = pd.DataFrame({"frame": rows["frame"], "id": rows["id"]})
    out[["x", "y", "z"]] = np.stack(rows["z"])
    for name, (i, j) in COV_COLUMNS.items():
        out[name] = cov[:, i, j]
    out["n_views"] = (cand >= 0).sum(axis=1)
    out["reproj_px"] = rows["reproj"]
    # A candidate that explains several tracks in one frame (a merged detection).
    shared = np.zeros(len(out), bool)
    for v in range(V):
        key = pd.DataFrame({"f": rows["frame"], "c": cand[:, v]})
        n = key.groupby(["f", "c"])["c"].transform("size").to_numpy()
        shared |= (cand[:, v] >= 0) & (n > 1)
    out["shared"] = shared
    fi = np.searchsorted(frames, out["frame"].to_numpy())
    for v, (name, vw) in enumerate(zip(names, views, strict=True)):
        has = cand[:, v] >= 0
        out[f"id_{name}"] = np.where(has, vw.ids[np.maximum(cand[:, v], 0)], -1)
        # the candidate's pixel: tracks that share a detection share it (smooth_tracks)
        uv = np.where(has[:, None], vw.xy[fi, np.maximum(cand[:, v], 0)], np.nan)
        out[f"u_{name}"], out[f"v_{name}"] = uv[:, 0], uv[:, 1]
    return out.sort_values(["frame", "id"]).reset_index(drop=True)


def repair_pairings(
    group: CameraGroup, linked: pd.DataFrame, tracks: dict[str, pd.DataFrame], p: dict
) -> tuple[pd.DataFrame, int]:
    """Undo 2D identity swaps that link3d carried into its cross-view pairings.

    Where two 3D tracks' candidates in one view come within ``repair_px`` of each other
    while they stay apart in every other view, the fish only pass each other in that
    view's image, and its 2D tracker may have swapped them there. Link3d then pairs each
    track's other views with the other fish's candidate in this one: a ghost point whose
    rays meet only roughly (e.g. the top view's y with the front view's x and z). The
    motion cannot tell (both fish move smoothly), the geometry can once the fish differ in
    the shared coordinate. So from the closest approach on, for as long as link3d kept both
    tracks' 2D ids in that view, the two tracks' candidates there are swapped when that
    lowers their summed triangulation residual (chi-square, the sigmas of
    :func:`weighted_points`) over the :data:`REPAIR_WINDOW` frames after the encounter by
    more than ``repair_margin``. Events are taken in time order, each on the candidates as
    the earlier ones left them.

    Parameters
    ----------
    group : CameraGroup
    linked : DataFrame
        Output of :func:`link3d`.
    tracks : dict of str to DataFrame
        The 2D tracks per view (all linked: a 2D id per row).
    p : dict
        ``repair_px``, ``repair_margin``, ``sigma_isolated_px``, ``sigma_merged_px``.

    Returns
    -------
    DataFrame
        ``linked`` with swapped candidates and their points re-triangulated.
    int
        Number of swaps.
    """
    names = group.names
    V = len(names)
    frames = np.unique(linked["frame"].to_numpy())
    views = [_View(tracks[v], frames) for v in names]
    if p["repair_px"] <= 0 or not all(vw.linked for vw in views) or V < 2:
        return linked, 0
    ids = np.unique(linked["id"].to_numpy())
    n = len(ids)
    fpos = np.searchsorted(frames, linked["frame"].to_numpy())
    kpos = np.searchsorted(ids, linked["id"].to_numpy())
    row = np.full((len(frames), n), -1)
    row[fpos, kpos] = np.arange(len(linked))
    cand = np.full((len(frames), n, V), -1)
    for v, (name, vw) in enumerate(zip(names, views, strict=True)):
        ids_v = linked[f"id_{name}"].to_numpy()
        cand[fpos, kpos, v] = np.where(np.isin(ids_v, vw.ids), np.searchsorted(vw.ids, ids_v), -1)

    def points(fr: np.ndarray, c: np.ndarray) -> tuple:
        """weighted_points of candidate columns ``c`` (len(fr), V) in frames ``fr``, and
        the residual chi-square per frame (NaN with fewer than two views)."""
        pix = np.stack([views[v].xy[fr, np.maximum(c[:, v], 0)] for v in range(V)])
        pix[(c < 0).T] = np.nan
        mer = np.stack([views[v].merged[fr, np.maximum(c[:, v], 0)] for v in range(V)])
        pts, cov, rep = weighted_points(group, pix, mer, p)
        sig = np.where(mer, p["sigma_merged_px"], p["sigma_isolated_px"])
        chi2 = np.where((c >= 0).sum(axis=1) >= 2, np.nansum((rep / sig) ** 2, axis=0), np.nan)
        return pts, cov, rep, chi2

    fidx = np.arange(len(frames))[:, None]
    xy = [  # (F, n, 2) per view: each track's candidate, px
        np.where(
            (cand[..., u] >= 0)[..., None], views[u].xy[fidx, np.maximum(cand[..., u], 0)], np.nan
        ).astype(np.float32)
        for u in range(V)
    ]

    def gap(u: int, a: int, b: int) -> np.ndarray:  # (F,): tracks a, b's candidates apart, px
        return np.linalg.norm(xy[u][:, a] - xy[u][:, b], axis=-1)

    swaps = 0
    changed = np.zeros(len(linked), bool)
    for v in range(V):
        events = []  # (closest approach, end of the encounter, a, b), pair by pair: O(F n) memory
        for a in range(n):
            for b in range(a + 1, n):
                d = gap(v, a, b)
                run = d < p["repair_px"]
                for u in range(V):
                    if u != v:
                        run &= gap(u, a, b) > p["repair_px"]
                if not run.any():
                    continue
                edges = np.flatnonzero(np.diff(np.r_[0, run.astype(int), 0]))
                for s, e in zip(edges[::2], edges[1::2], strict=True):
                    events.append((s + int(np.argmin(d[s:e])), e, a, b))
        events.sort()
        for t0, t1, a, b in events:
            if t1 >= len(frames):
                continue
            # link3d carried the pairing it had after the encounter as long as it kept
            # both tracks' 2D ids in this view: a swap holds that far
            ida, idb = cand[t1, a, v], cand[t1, b, v]
            ca_v, cb_v = cand[t1:, a, v], cand[t1:, b, v]
            stop = np.flatnonzero(((ca_v >= 0) & (ca_v != ida)) | ((cb_v >= 0) & (cb_v != idb)))
            end = t1 + (int(stop[0]) if len(stop) else len(frames) - t1)
            span = np.arange(t0, end)
            span = span[(cand[span, a, v] >= 0) & (cand[span, b, v] >= 0)]
            fr = span[span < t1 + REPAIR_WINDOW]
            if len(fr) < 2:
                continue
            ca, cb = cand[fr, a].copy(), cand[fr, b].copy()
            keep = np.nansum(points(fr, ca)[3]) + np.nansum(points(fr, cb)[3])
            sa, sb = ca.copy(), cb.copy()
            sa[:, v], sb[:, v] = cb[:, v], ca[:, v]
            swap = np.nansum(points(fr, sa)[3]) + np.nansum(points(fr, sb)[3])
            if keep - swap > p["repair_margin"]:
                fr = span
                cand[fr, a, v], cand[fr, b, v] = cand[fr, b, v], cand[fr, a, v].copy()
                changed[row[fr, a][row[fr, a] >= 0]] = True
                changed[row[fr, b][row[fr, b] >= 0]] = True
                swaps += 1
                log.debug(
                    "repair: view %s, tracks %d/%d, frames %d-%d: chi2 %.0f -> %.0f",
                    names[v],
                    ids[a],
                    ids[b],
                    frames[fr[0]],
                    frames[fr[-1]],
                    keep,
                    swap,
                )
    if not swaps:
        return linked, 0
    out = linked.copy()
    r = np.flatnonzero(changed)
    c = cand[fpos[r], kpos[r]]
    pts, cov, rep, _ = points(fpos[r], c)
    ok = np.isfinite(pts).all(axis=1)
    r, c, pts, cov, rep = r[ok], c[ok], pts[ok], cov[ok], rep[:, ok]
    cols = out.columns
    out.iloc[r, [cols.get_loc(k) for k in ("x", "y", "z")]] = pts
    for name, (i, j) in COV_COLUMNS.items():
        out.iloc[r, cols.get_loc(name)] = cov[:, i, j]
    out.iloc[r, cols.get_loc("reproj_px")] = np.nanmean(rep, axis=0)
    for v, (name, vw) in enumerate(zip(names, views, strict=True)):
        out.iloc[r, cols.get_loc(f"id_{name}")] = np.where(
            c[:, v] >= 0, vw.ids[np.maximum(c[:, v], 0)], -1
        )
    return out, swaps


def _nearest_other(table: pd.DataFrame) -> np.ndarray:
    """Per row, the 3D distance (mm) to the nearest other track in the same frame (inf if none)."""
    out = np.full(len(table), np.inf)
    xyz = table[["x", "y", "z"]].to_numpy(float)
    order = np.argsort(table["frame"].to_numpy(), kind="stable")
    frames = table["frame"].to_numpy()[order]
    bounds = np.flatnonzero(np.diff(frames)) + 1
    for idx in np.split(order, bounds):
        if len(idx) > 1:
            d = np.linalg.norm(xyz[idx, None] - xyz[None, idx], axis=-1)
            np.fill_diagonal(d, np.inf)
            out[idx] = d.min(axis=1)
    return out


def _gap_rows(linked: pd.DataFrame, max_gap: int) -> pd.DataFrame:
    """Rows for the missing frames inside each id's gaps of at most ``max_gap`` frames.

    Positions are linearly interpolated; ``n_views`` is 0 and ``_fill`` True.
    """
    parts = []
    for fid, g in linked.sort_values("frame").groupby("id"):
        f = g["frame"].to_numpy()
        gap = np.diff(f)
        for i in np.flatnonzero((gap > 1) & (gap <= max_gap + 1)):
            fr = np.arange(f[i] + 1, f[i + 1])
            w = ((fr - f[i]) / gap[i])[:, None]
            a = g[["x", "y", "z"]].to_numpy(float)
            xyz = (1 - w) * a[i] + w * a[i + 1]
            parts.append(
                pd.DataFrame(
                    {"frame": fr, "id": fid, "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
                )
            )
    if not parts:
        return linked.iloc[:0]
    out = pd.concat(parts, ignore_index=True)
    return out.assign(n_views=0, shared=False, _fill=True)


def view_rows(linked: pd.DataFrame, t: pd.DataFrame, view: str, columns: list[str]) -> pd.DataFrame:
    """Per 3D row, the columns of the 2D row it used in ``view`` (through ``id_<view>``).

    Parameters
    ----------
    linked : DataFrame
        ``frame, id_<view>`` (the 2D id used, -1 if none).
    t : DataFrame
        The view's 2D tracks: ``frame, id`` and ``columns``.
    view : str
    columns : list of str

    Returns
    -------
    DataFrame
        ``columns``, one row per row of ``linked`` in its order (default index), NaN where
        the 3D row used no 2D row of the view (external detections carry id -1: nothing
        to look up).
    """
    col = f"id_{view}"
    obs = t[["frame", "id", *columns]].rename(columns={"id": col})
    obs = obs[obs[col] >= 0].drop_duplicates(["frame", col])
    m = linked[["frame", col]].reset_index(drop=True).merge(obs, on=["frame", col], how="left")
    return m[columns]


def body_lengths(
    group: CameraGroup,
    linked: pd.DataFrame,
    tracks: dict[str, pd.DataFrame],
    fps: float = 30.0,
) -> tuple[np.ndarray, str | None]:
    """Body length of the fish of every 3D row, mm, from the view where it is steadiest.

    A view's length of a fish alone in its blob (``n_in_blob == 1``) is its 2D ellipse's
    ``major`` (px) divided by the view's scale along the body at the 3D point (px/mm: the
    projection of a 1 mm segment along the body, so the foreshortening, refraction and
    distortion are all in). The body's direction is the 3D motion over
    +-:data:`LENGTH_DIR_S`. A top view sees the body foreshortened only by its pitch, a
    side view by the heading too, so its lengths vary far more. The view used is the one
    whose lengths vary least within blocks of :data:`LENGTH_BLOCK_S` of one id (median
    absolute deviation / median); none if that exceeds :data:`LENGTH_MAX_SPREAD`.

    Parameters
    ----------
    group : CameraGroup
    linked : DataFrame
        ``frame, id, x, y, z`` (mm) and ``id_<view>`` (the 2D id used, -1 if none).
    tracks : dict of str to DataFrame
        2D tracks per view; views without ``major`` and ``n_in_blob`` are skipped.
    fps : float
        Frame rate, 1/s.

    Returns
    -------
    lengths : ndarray, shape (len(linked),)
        mm; NaN where the chosen view does not see the fish alone, where the length is
        more than :data:`LENGTH_MAX_DEVIATION` off the view's median, where the fish moved
        less than :data:`LENGTH_MIN_SPEED_MM_S` (no direction: a resting fish gets no
        length), where it is seen closer to end-on than :data:`LENGTH_MIN_FORESHORTENING`
        (the scale along the body / the scale across the line of sight), or where no view
        is used.
    view : str or None
        The view used.
    """
    X = linked[["x", "y", "z"]].to_numpy(float)
    k = max(int(round(LENGTH_DIR_S * fps)), 1)
    motion = _shifted(linked, X, k, None) - _shifted(linked, X, -k, None)
    speed = np.linalg.norm(motion, axis=1)
    with np.errstate(invalid="ignore"):
        moving = speed * fps / (2 * k) > LENGTH_MIN_SPEED_MM_S  # NaN: False
    u = motion / np.where(moving, speed, 1.0)[:, None]
    block_frames = max(int(round(LENGTH_BLOCK_S * fps)), 1)
    found = None  # (spread, view, lengths) of the steadiest view so far
    for v, t in tracks.items():
        col = f"id_{v}"
        if col not in linked or not {"major", "n_in_blob"} <= set(t) or v not in group.names:
            continue
        m = view_rows(linked, t, v, ["major", "n_in_blob"])
        ok = (m["n_in_blob"].to_numpy(float) == 1) & np.isfinite(m["major"].to_numpy(float))
        ok &= np.isfinite(X).all(axis=1) & moving
        if ok.sum() < LENGTH_MIN_ROWS:
            continue
        cam = group[v]
        Xo, uo = X[ok], u[ok]
        along = np.linalg.norm(cam.project(Xo + 0.5 * uo) - cam.project(Xo - 0.5 * uo), axis=1)
        # the scale across the line of sight (two unit steps, crossed with the axis least
        # along it), to tell how side-on the body is seen
        sight = Xo - cam.center
        sight /= np.linalg.norm(sight, axis=1, keepdims=True)
        e1 = np.cross(sight, np.eye(3)[np.argmin(np.abs(sight), axis=1)])
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(sight, e1)
        p0 = cam.project(Xo)
        across = 0.5 * (
            np.linalg.norm(cam.project(Xo + e1) - p0, axis=1)
            + np.linalg.norm(cam.project(Xo + e2) - p0, axis=1)
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            length_ok = m["major"].to_numpy(float)[ok] / along
            side_on = along / across > LENGTH_MIN_FORESHORTENING
        good = side_on & np.isfinite(length_ok)
        if good.any():  # far from every fish's length: two fish seen as one, a part of one
            typical = np.median(length_ok[good])
            good &= np.abs(length_ok - typical) < LENGTH_MAX_DEVIATION * typical
        rows = np.flatnonzero(ok)[good]
        if rows.size < LENGTH_MIN_ROWS:
            continue
        length = np.full(len(X), np.nan)
        length[rows] = length_ok[good]
        block = pd.DataFrame(
            {"id": linked["id"].to_numpy()[rows], "b": linked["frame"].to_numpy()[rows]}
        )
        block["b"] //= block_frames
        med = pd.Series(length[rows]).groupby([block["id"], block["b"]]).transform("median")
        spread = float(np.median(np.abs(length[rows] - med)) / np.median(length[rows]))
        log.debug(
            "body length in view %s: median %.1f mm, spread %.3f",
            v,
            np.median(length[rows]),
            spread,
        )
        if spread < LENGTH_MAX_SPREAD and (found is None or spread < found[0]):
            found = (spread, v, length)
    if found is None:
        return np.full(len(X), np.nan), None
    return found[2], found[1]


def _row_keys(linked: pd.DataFrame) -> np.ndarray:
    """One int64 key per row, ``id * 2**32 + frame``: the row of (id, frame) +- k frames is
    the key +- k."""
    return linked["id"].to_numpy().astype(np.int64) * (1 << 32) + linked["frame"].to_numpy(np.int64)


def _shifted(linked: pd.DataFrame, values: np.ndarray, k: int, fill) -> np.ndarray:
    """``values`` of the same id's row ``k`` frames later (earlier for k < 0), ``fill`` where
    there is none; shape ``values.shape``."""
    key = _row_keys(linked)
    s = pd.DataFrame(np.asarray(values).reshape(len(key), -1), index=key)
    s = s[~s.index.duplicated()]
    out = s.reindex(key + k).to_numpy()
    out = np.where(pd.isna(out), fill, out) if fill is not None else out
    return out.reshape(np.shape(values))


def _runs_without(linked: pd.DataFrame, flag: np.ndarray, has: np.ndarray) -> np.ndarray:
    """Rows of the runs of ``flag`` (consecutive frames of one id) where no row ``has``.

    Parameters
    ----------
    linked : DataFrame
        ``frame, id``.
    flag, has : ndarray of bool, shape (len(linked),)

    Returns
    -------
    ndarray of bool, shape (len(linked),)
    """
    order = np.lexsort((linked["frame"].to_numpy(), linked["id"].to_numpy()))
    f = np.asarray(flag, bool)[order]
    fid, fr = linked["id"].to_numpy()[order], linked["frame"].to_numpy()[order]
    new_run = np.ones(len(f), bool)
    new_run[1:] = (fid[1:] != fid[:-1]) | (fr[1:] != fr[:-1] + 1) | (f[1:] != f[:-1])
    run = np.cumsum(new_run)
    n_has = np.bincount(run, weights=np.asarray(has, bool)[order].astype(float))
    out = np.zeros(len(f), bool)
    out[order] = f & (n_has[run] == 0)
    return out


def _trim_runs(linked: pd.DataFrame, flag: np.ndarray, k: int) -> np.ndarray:
    """``flag`` (bool, one per row) less the first and last ``k`` frames of each run of one
    id (a row stays if the id's rows ``k`` frames before and after are flagged too)."""
    out = np.asarray(flag, bool).copy()
    for d in range(1, k + 1):
        out &= _shifted(linked, flag, d, False).astype(bool)
        out &= _shifted(linked, flag, -d, False).astype(bool)
    return out


def relink(
    linked: pd.DataFrame,
    tracks: dict[str, pd.DataFrame],
    near_mm: float = 10.0,
    max_gap: int = 15,
    cameras: CameraGroup | None = None,
    fps: float = 30.0,
) -> pd.DataFrame:
    """Re-decide 3D identities across interactions, offline, with the motion on both sides.

    The 3D analogue of :func:`zf3d.stitch.stitch`: a 3D track's *tracklets* are its runs of
    frames where the fish is alone in its blob in at least one view (its 2D identity there
    is reliable); tracklet ends are re-linked to tracklet starts by the forward and
    backward constant-velocity costs of :func:`zf3d.stitch.link_costs` in 3D (mm), and the
    measurements inside the interactions follow their chains' interpolation (none farther
    than :data:`RELINK_GAP_ROW_MM` from it: that row is dropped); each run's
    first and last :data:`RELINK_TRIM_FRAMES` frames count as interaction, and so, with
    the body lengths, do runs without a single length (on the 10-fish, 1800-frame
    recording, 3D IDF1 0.650 / 0.752 / 0.669 -> 0.771 / 0.749 / 0.759). After an
    interaction in which the fish shared a blob with more than the stitch's ``max_group``
    fish in every view (a shoal), the motion alone does not re-decide the links (synthetic
    stereo, 10 fish, tracker seeds 0-2: 3D switches 57 / 61 / 87 -> 46 / 50 / 83): the
    linker's identities stand. With the body lengths (``cameras``) every link is
    re-decided, by the motion and the lengths (wrong links on the 10-fish, 1800-frame
    recording, tracker seeds 0-2: 17 / 12 / 13 -> 11 / 10 / 8). Without a 2D identity
    in any view (external detections) the linker's own links get no bonus: they carry no
    evidence (3D-ZeF degraded, sequence 01, 3 degradation seeds: IDF1 0.597 -> 0.750).

    Parameters
    ----------
    linked : DataFrame
        Output of :func:`link3d` (``frame, id, x, y, z, ..., id_<view>``).
    tracks : dict of str to DataFrame
        The 2D tracks per view (``frame, id, n_in_blob``).
    near_mm : float
        With unlinked candidates (external detections, no 2D identity), a fish is alone
        where its candidates are its own in two views and every other track is at least
        this far, mm.
    max_gap : int
        With unlinked candidates, gaps of a track up to this many frames are bridged
        when the fish stays away from the others.
    cameras : CameraGroup, optional
        With the cameras, the link costs include the body length (mm) of
        :func:`body_lengths`: the stitch's robust length term on the tracklets' median
        lengths (``length_noise``), and links after a shoal's merge are re-decided too.
    fps : float
        Frame rate, 1/s (for :func:`body_lengths`).

    Returns
    -------
    DataFrame
        ``linked`` with ids changed where the motion (and the lengths) favour another
        continuation (rows inside interactions that no chain takes are dropped).
    """
    from zf3d.stitch import stitch

    unlinked = [v for v, t in tracks.items() if not (t["id"] >= 0).all()]
    linked = linked.assign(_fill=False)
    if unlinked and "shared" in linked:
        # Unlinked candidates (external detections) carry no 2D identity: a fish is alone
        # where its candidates are its own and every other track is away. Short gaps (a
        # dropped detection) are filled by interpolation, so they break a tracklet only
        # where the fish was near another.
        linked = pd.concat([linked, _gap_rows(linked, max_gap)], ignore_index=True)
        linked = linked.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)
        alone = ~linked["shared"].fillna(False).to_numpy(bool)
        alone &= _nearest_other(linked) >= near_mm
        alone = _trim_runs(linked, alone, RELINK_TRIM_FRAMES_UNLINKED)
    else:
        alone = np.zeros(len(linked), bool)
    # the smallest blob the fish is in over the views (2: not known), for the stitch's
    # max_group: without lengths, after a merge of many fish in every view the linker's
    # identities stand
    group = np.full(len(linked), np.inf)
    alone_2d = np.zeros(len(linked), bool)
    for v, t in tracks.items():
        col = f"id_{v}"
        if col not in linked or "n_in_blob" not in t or v in unlinked:
            continue
        n_v = view_rows(linked, t, v, ["n_in_blob"])["n_in_blob"].to_numpy(float)
        alone_2d |= n_v == 1
        group = np.fmin(group, np.where(n_v >= 1, n_v, np.inf))
    # The first and last frames of a fish's run alone are not used for the links: there
    # the 3D point, triangulated from 2D estimates that still lag behind or are pulled
    # towards the other fish of the interaction, gives tracklet ends whose positions and
    # velocities mislead the motion costs (RELINK_TRIM_FRAMES 3, the stereo A/B sets:
    # 5 fish IDF1 0.887 -> 0.928, 10 fish 0.716 -> 0.762, the demo's 3 seeds 0.908 ->
    # 0.984). Detections without 2D identity are alone only 10 mm from every other fish
    # already: one frame is trimmed there (above).
    alone |= _trim_runs(linked, alone_2d, RELINK_TRIM_FRAMES)
    if not alone.any():
        return linked.drop(columns="_fill")
    group = np.where(np.isfinite(group), np.maximum(group, 2), 2).astype(np.int64)
    df = linked.assign(n_in_blob=np.where(alone, 1, group), coasting=False)
    if cameras is not None:
        lengths, view = body_lengths(cameras, linked, tracks, fps)
        log.info(
            "relink: body lengths %s",
            "of no view (none steady enough)"
            if view is None
            else f"from view {view}, median {np.nanmedian(lengths):.1f} mm",
        )
        if view is not None:
            df["major"] = lengths
            # A run alone without a single length (median 8 frames: alone in one view
            # only, or slow) is a weak step between two tracklets that have lengths:
            # it counts as interaction, so the lengths on either side meet in one link.
            alone &= ~_runs_without(df, alone, np.isfinite(lengths))
            df["n_in_blob"] = np.where(alone, 1, group)
    df = df.assign(_row=np.arange(len(df)))
    identities = [v for v, t in tracks.items() if len(t) and (t["id"] >= 0).all()]
    if not identities and "shared" in df:
        # Without a 2D identity in any view, link3d's own link through an interaction in
        # which its track shared a detection with another is its Kalman filter's pick of
        # two equal points, no evidence: it gets no bonus over the motion.
        df["id_guessed"] = df["shared"].fillna(False).to_numpy(bool)
    # link3d's points are triangulated measurements, yet a position noise in the tracklet
    # ends' velocities cost the demo's relink its right changes (stitch's ``filtered``).
    # Lengths in mm (no depth ambiguity) say who is who after a shoal's merge too, where
    # the motion alone does not: with them no merge is too large to re-decide.
    out = stitch(
        df,
        {"max_group": 0} if "major" in df else None,
        ("x", "y", "z"),
        complete=False,
        filtered=True,
        length_noise=(LENGTH_SIGMA_MM, LENGTH_SIGMA_FRAME_MM),
        max_gap_distance=RELINK_GAP_ROW_MM,
    )  # logs the changes
    out = out[~out["_fill"].to_numpy(bool)].drop(columns="major", errors="ignore")
    changed = int((out["id"].to_numpy() != df["id"].to_numpy()[out["_row"].to_numpy()]).sum())
    log.info("relink: %d of %d 3D rows changed identity", changed, int((~df["_fill"]).sum()))
    helpers = ["n_in_blob", "coasting", "_row", "_fill", "id_guessed"]
    out = out.drop(columns=helpers, errors="ignore")
    return out.reset_index(drop=True)


def fuse(
    group: CameraGroup,
    tracks: dict[str, pd.DataFrame],
    n_fish: int,
    fps: float,
    params: dict | None = None,
    sources: list | None = None,
    params2d: dict | None = None,
) -> pd.DataFrame:
    """2D tracks of every view to smoothed 3D tracks.

    With ``method: track3d`` (``auto``'s choice where ``sources`` has every view) the linked
    tracks only start :func:`zf3d.track3d.track`'s 3D particle filters, which then follow
    the fish through the videos (:func:`resolve_method`).

    Parameters
    ----------
    group : CameraGroup
        Calibrated cameras (at least two), world frame of the result.
    tracks : dict of str to DataFrame
        2D tracks per view name of ``group`` (``frame, id, x, y``, px).
    n_fish : int
        Number of fish.
    fps : float
        Frame rate, 1/s.
    params : dict
        The ``fuse3d`` config section.
    sources : list of zf3d.io.video.FrameSource, optional
        ``method: track3d``: every camera's video, in the order of ``group``.
    params2d : dict, optional
        ``method: track3d``: the ``track2d`` config section (detection).

    Returns
    -------
    DataFrame
        ``frame, id, x, y, z`` (mm), ``vx, vy, vz`` (mm/s), ``sigma_mm`` (position std:
        sqrt of the mean variance), ``cov_xx, cov_xy, cov_xz, cov_yy, cov_yz, cov_zz``
        (the position's covariance, mm^2: the smoother's marginal, or the triangulation's
        with the smoother off, NaN where unknown), ``n_views`` (views of the raw
        measurement, 0 = bridged by the motion prior), ``reproj_px`` (reprojection error
        of the raw measurement), ``id_<view>`` (the 2D id used in each view, -1 if none).
    """
    p = with_defaults(params)
    if len(group) < 2:
        raise Zf3dError("fuse3d needs at least two calibrated views")
    missing = [v for v in group.names if v not in tracks]
    if missing:
        raise Zf3dError(f"fuse3d: no 2D tracks for view(s) {missing}")
    method = resolve_method(p["method"], sources is not None and len(sources) == len(group))
    linked = link3d(group, tracks, n_fish, fps, p)
    linked, n_swaps = repair_pairings(group, linked, tracks, p)
    if n_swaps:
        log.info("repair: %d cross-view pairings swapped back", n_swaps)
    if p["relink"]:
        cams = group if p["appearance"] else None
        linked = relink(linked, tracks, p["shadow_mm"], p["max_gap_frames"], cams, fps)
    res = smooth_tracks(linked, fps, p, group)
    if method == "track3d":
        from zf3d import track3d

        linked = track3d.track(
            group, sources, res, tracks, n_fish, fps, p["track3d"], params2d, p["link_gate_px"]
        )
        res = smooth_tracks(linked, fps, p)
    # track3d's positions are no triangulations: no reprojection error to report
    reproj = res["reproj_px"].dropna()
    log.info(
        "fused %d views (%s): %d measured 3D points, %d 3D rows for %d ids%s",
        len(group),
        method,
        len(linked),
        len(res),
        res["id"].nunique(),
        f", median reprojection {reproj.median():.2f} px" if len(reproj) else "",
    )
    res.attrs["method"] = method
    return res


def resolve_method(method: str, videos: bool) -> str:
    """The 3D method that runs: ``auto`` is ``track3d`` where every view has a video and
    ``link`` where some view has detections only.

    Parameters
    ----------
    method : str
        ``fuse3d.method``: auto, link or track3d.
    videos : bool
        Whether every view has a video.

    Raises
    ------
    Zf3dError
        For an unknown method, or ``track3d`` without every view's video.
    """
    if method not in METHODS:
        raise Zf3dError(f"fuse3d.method: {method!r}; use one of {', '.join(METHODS)}")
    if method == "auto":
        return "track3d" if videos else "link"
    if method == "track3d" and not videos:
        raise Zf3dError(
            "fuse3d.method track3d reads every view's video, and some have none; "
            "use fuse3d.method: link (or auto)"
        )
    return method


def _shared_rays(
    group: CameraGroup, linked: pd.DataFrame, seg: np.ndarray, k: np.ndarray, p: dict
) -> tuple[list, np.ndarray]:
    """The detections that several tracks share, as rays through the mean of their fish.

    A detection taken by several tracks in one frame (``u_<view>, v_<view>`` equal) is the
    centre of their merged blob. Each row that shares one is carried by rays instead of
    its triangulated point: the shared detection's ray passes through the mean of the
    sharing fish (``sigma_merged_px`` across it, as link3d locates a merged fish), the
    row's own detections' rays through its fish (``sigma_isolated_px``).

    Parameters
    ----------
    group : CameraGroup
    linked : DataFrame
        :func:`link3d`'s rows (after any relink), ``u_<view>, v_<view>`` included.
    seg, k : ndarray, shape (len(linked),), int
        Each row's segment and its index within the segment.
    p : dict
        The ``fuse3d`` section.

    Returns
    -------
    rays : list of tuple
        ``(segments, RayObservation)``; the observation's members are ``(segment, k)``.
    joint : ndarray, shape (len(linked),), bool
        Rows carried by rays.
    """
    from zf3d.smooth import RayObservation

    frame = linked["frame"].to_numpy()
    pts = linked[["x", "y", "z"]].to_numpy(float)
    per_view = []
    joint = np.zeros(len(linked), bool)
    own = np.zeros(len(linked), bool)
    too_many = np.zeros(len(linked), bool)
    for cam in group.cameras:
        cols = [f"u_{cam.name}", f"v_{cam.name}"]
        if not set(cols) <= set(linked.columns):
            return [], joint
        uv = linked[cols].to_numpy(float)
        has = np.isfinite(uv).all(axis=1)
        key = pd.DataFrame({"f": frame, "u": uv[:, 0], "v": uv[:, 1]})[has]
        det = np.full(len(linked), -1)
        det[has] = key.groupby(["f", "u", "v"], sort=False).ngroup().to_numpy()
        n = np.where(has, np.bincount(det[has], minlength=1)[np.maximum(det, 0)], 0)
        joint |= n > 1
        own |= n == 1
        too_many |= n > RAY_MAX_SHARE
        per_view.append((cam, uv, has, det, n > 1))
    # Rays carry a row that shares a detection and has one of its own. Shared in every
    # view, the tracks are merged fish or two tracks on one fish; the motion could not
    # tell them apart: such rows (and a detection shared by more fish than a ray factor
    # takes) keep their triangulated point, and so do the rows sharing a detection with
    # them, until every shared detection's fish are all carried by rays or none.
    joint &= own & ~too_many
    changed = True
    while changed:
        before = joint.copy()
        for *_, det, shared in per_view:
            joint &= ~(np.isin(det, det[shared & ~joint]) & shared)
        changed = bool((before != joint).any())
    rays = []
    for cam, uv, has, det, shared in per_view:
        shared = shared & joint
        own = joint & has & ~shared
        rows = np.flatnonzero(shared | own)
        if not rows.size:
            continue
        # one observation per detection: the shared ones once, with all their rows
        order = rows[np.argsort(det[rows], kind="stable")]
        starts = np.flatnonzero(np.r_[True, np.diff(det[order]) != 0])
        firsts = order[starts]
        o, d = cam.rays(uv[firsts])
        for j, members in enumerate(np.split(order, starts[1:])):
            if not np.isfinite(o[j]).all():
                continue  # the ray misses the interface: the triangulated point stays
            centre = pts[members].mean(axis=0)
            depth = max(float(np.linalg.norm(centre - cam.center)), 1.0)
            sig_px = p["sigma_merged_px"] if len(members) > 1 else p["sigma_isolated_px"]
            obs = RayObservation(
                [(int(seg[m]), int(k[m])) for m in members],
                o[j],
                d[j],
                sig_px * depth / cam.K[0, 0],
            )
            rays.append((np.unique(seg[members]), obs))
    return rays, joint


def smooth_tracks(
    linked: pd.DataFrame, fps: float, params: dict | None = None, group: CameraGroup | None = None
) -> pd.DataFrame:
    """Every 3D track smoothed with :func:`zf3d.smooth.smooth_joint` (GTSAM).

    One smoothing run per segment: a track lost for longer than ``max_gap_frames`` is not
    bridged across its gap. With ``smoother.fit_noise``, the white-noise acceleration and a
    measurement-covariance scale are fitted to the measurements first
    (:func:`zf3d.kalman.fit_noise`). With ``group`` (and ``smoother.joint``), segments that
    share a detection (fish merged in one view) are smoothed together: the shared
    detection's ray passes through the mean of their fish (:func:`_shared_rays`), so a
    merge in one view leaves each fish where the other view and the motion put it instead
    of both at the blob's centre.

    Parameters
    ----------
    linked : DataFrame
        Measured 3D points: ``frame, id, x, y, z`` (mm), ``cov_xx ... cov_zz`` (mm^2, NaN:
        the isotropic ``measurement_sigma_mm``), ``shared`` (the point stood for several
        fish), ``n_views``, ``reproj_px`` and ``id_<view>``; optionally ``restart`` (the
        track jumps here: a new segment).
    fps : float
        1/s.
    params : dict
        The ``fuse3d`` config section.

    Returns
    -------
    DataFrame
        As :func:`fuse` returns; ``attrs["smoother"]`` holds the noise used.
    """
    from zf3d.smooth import smooth_joint, smooth_track_fixed_lag  # the only gtsam user

    p = with_defaults(params)
    out = []
    sm = p["smoother"]
    # One smoothing run per segment: a track lost for longer than max_gap_frames is not
    # bridged across its gap.
    linked = linked.sort_values(["id", "frame"]).reset_index(drop=True)
    new_seg = (linked["id"].diff() != 0) | (linked["frame"].diff() > p["max_gap_frames"] + 1)
    if "restart" in linked:  # a track that re-started elsewhere jumps
        new_seg |= linked["restart"].eq(True)
    seg_of_row = new_seg.cumsum().to_numpy() - 1
    segments = []
    for _, g in linked.groupby(seg_of_row):
        frames = np.arange(g["frame"].min(), g["frame"].max() + 1)
        dense = g.set_index("frame").reindex(frames)
        cov = covariance_matrices(dense)
        # rows without a covariance get the smoother's isotropic fallback
        cov[~np.isfinite(cov).all(axis=(1, 2))] = np.eye(3) * sm["measurement_sigma_mm"] ** 2
        # An unlinked detection that explains several fish is their blob's centre, off
        # each fish by about half their distance for the whole merge: the motion prior
        # bridges the merge, the detection only bounds it.
        cov[dense["shared"].eq(True).to_numpy()] *= sm["shared_scale"]
        segments.append((g["id"].iloc[0], frames, dense, cov))
    accel, scale = sm["accel_sigma_mm_s2"], 1.0
    fit = None
    if sm["enabled"] and sm["fit_noise"]:
        try:
            fit = fit_noise(
                [d[["x", "y", "z"]].to_numpy(float) for _, _, d, _ in segments],
                [c for *_, c in segments],
                fps,
                accel0_mm_s2=accel,
            )
        except ValueError as exc:  # too few measurements: keep the configured noise
            log.warning("smoother: %s; using accel_sigma_mm_s2 = %g", exc, accel)
    if fit is not None:
        accel, scale = fit.accel_sigma_mm_s2, fit.measurement_scale
        log.info(
            "smoother noise fitted to %d measurements: white-noise acceleration %.0f mm/s^2, "
            "measurement covariances x %.2f",
            fit.n_measurements,
            accel,
            scale,
        )
    # Segments tied by shared detections are smoothed as one graph (batch mode only).
    rays, joint = [], np.zeros(len(linked), bool)
    if group is not None and sm["enabled"] and sm["joint"] and sm["fixed_lag_s"] <= 0:
        k_of_row = (
            linked["frame"].to_numpy() - np.array([f[0] for _, f, _, _ in segments])[seg_of_row]
        )
        rays, joint = _shared_rays(group, linked, seg_of_row, k_of_row, p)
        for r in np.flatnonzero(joint):
            # the rays carry the row; its triangulated point only anchors it, weakly
            segments[seg_of_row[r]][3][k_of_row[r]] = np.eye(3) * SINGLE_VIEW_ALONG_MM**2 / scale
    # segments that share a detection: one graph
    ties = np.array([(s[0], t) for s, _ in rays for t in s[1:]], int).reshape(-1, 2)
    tied = coo_matrix((np.ones(len(ties)), (ties[:, 0], ties[:, 1])), (len(segments),) * 2)
    _, roots = connected_components(tied, directed=False)
    if rays:
        ray_roots = roots[[int(s[0]) for s, _ in rays]]
        log.info(
            "smoother: %d rows share a detection with another track and are carried by "
            "rays; %d segments smoothed together in %d groups",
            int(joint.sum()),
            int(np.isin(roots, ray_roots).sum()),
            len(np.unique(ray_roots)),
        )
    results: dict[int, tuple] = {}
    for r0 in tqdm(np.unique(roots), desc="smooth", unit="group", leave=False):
        members = np.flatnonzero(roots == r0)
        dense_m = [segments[a][2] for a in members]
        meas = [d[["x", "y", "z"]].to_numpy(float) for d in dense_m]
        if not sm["enabled"]:  # the triangulated points, with their triangulation covariance
            for a, m, d in zip(members, meas, dense_m, strict=True):
                vel = np.gradient(m, 1.0 / fps, axis=0) if len(m) > 1 else np.zeros_like(m)
                results[a] = (m, vel, covariance_matrices(d))
            continue
        kw = {
            "measurement_sigma_mm": sm["measurement_sigma_mm"],
            "accel_sigma_mm_s2": accel,
            "robust": sm["robust"],
            "robust_k": sm["robust_k"],
        }
        covs = [scale * segments[a][3] for a in members]
        if sm["fixed_lag_s"] > 0:  # streaming: each frame final after the lag
            res = [
                smooth_track_fixed_lag(m, fps, sm["fixed_lag_s"], covariances=c, **kw)
                for m, c in zip(meas, covs, strict=True)
            ]
        else:
            local = {int(a): i for i, a in enumerate(members)}
            obs = [
                replace(
                    o,
                    members=[(local[a], kk) for a, kk in o.members],
                    sigma_mm=o.sigma_mm * np.sqrt(scale),
                )
                for segs, o in rays
                if int(segs[0]) in local
            ]
            res = smooth_joint(meas, fps, covariances=covs, rays=obs, **kw)
        for a, rr in zip(members, res, strict=True):
            results[a] = (rr.positions, rr.velocities, rr.covariances)
    for a, (fid, frames, dense, _) in enumerate(segments):
        pos, vel, cov = results[a]
        df = pd.DataFrame(
            {
                "frame": frames,
                "id": int(fid),
                "x": pos[:, 0],
                "y": pos[:, 1],
                "z": pos[:, 2],
                "vx": vel[:, 0],
                "vy": vel[:, 1],
                "vz": vel[:, 2],
                "sigma_mm": np.sqrt(np.trace(cov, axis1=1, axis2=2) / 3.0),
                **covariance_columns(cov),
                "n_views": dense["n_views"].fillna(0).astype(int).to_numpy(),
                "reproj_px": dense["reproj_px"].to_numpy(float),
                **{
                    c: dense[c].fillna(-1).astype(int).to_numpy()
                    for c in dense.columns
                    if c.startswith("id_")
                },
            }
        )
        out.append(df)
    res = pd.concat(out, ignore_index=True).sort_values(["frame", "id"]).reset_index(drop=True)
    if sm["enabled"]:
        res.attrs["smoother"] = {"accel_sigma_mm_s2": accel, "measurement_scale": scale}
    return res


def relabel_2d(tracks2d: pd.DataFrame, fused: pd.DataFrame, view: str) -> pd.DataFrame:
    """One view's 2D tracks with the 3D identities.

    Every 3D row records the 2D id it used in each view (``id_<view>``). A 2D row used by a
    3D track takes that track's id; the other rows of the same 2D id (frames where the 3D
    track coasted or used another candidate) take the 3D id of the nearest use before and
    after when both agree, else -1 (undecided: the 2D and 3D identities part there).

    Parameters
    ----------
    tracks2d : DataFrame
        The view's 2D tracks (``frame, id, x, y, ...``).
    fused : DataFrame
        The 3D tracks with ``id_<view>`` (:func:`fuse`).
    view : str

    Returns
    -------
    DataFrame
        ``tracks2d`` sorted by frame with ``id`` the 3D id (-1 undecided) and ``id2d`` the
        2D tracker's id.

    Raises
    ------
    Zf3dError
        ``fused`` has no ``id_<view>`` column.
    """
    col = f"id_{view}"
    if col not in fused:
        raise Zf3dError(f"relabel_2d: the 3D tracks have no {col} column (view {view!r})")
    used = fused.loc[fused[col] >= 0, ["frame", col, "id"]].rename(
        columns={col: "id2d", "id": "id3d"}
    )
    used = used.drop_duplicates(["frame", "id2d"])
    t = tracks2d.rename(columns={"id": "id2d"}).sort_values(["id2d", "frame"])
    t = t.merge(used, on=["frame", "id2d"], how="left")
    g = t.groupby("id2d")["id3d"]
    before, after = g.ffill(), g.bfill()
    fill = np.where(before.to_numpy() == after.to_numpy(), before.to_numpy(), np.nan)
    ids = np.where(t["id3d"].notna(), t["id3d"].to_numpy(), fill)
    t["id"] = np.where(np.isnan(ids), -1, ids).astype(np.int64)
    cols = ["frame", "id", "id2d"] + [c for c in tracks2d.columns if c not in ("frame", "id")]
    return t[cols].sort_values(["frame", "id"], kind="stable").reset_index(drop=True)

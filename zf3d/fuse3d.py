"""Fuse the 2D tracks of several views into 3D tracks.

Three steps, each a pure function on tables and arrays:

1. :func:`associate` pairs, per frame, the tracked fish of the first view with those of
   each other view: cost = distance between their back-projected rays (mm), gated, with a
   bonus for a pairing that continues the previous frame's; unmatched candidates allowed.
   A fish merged with another in one view has its own particle-filter estimate there, so
   each member of a merged blob pairs with a different fish of the other view.
2. :func:`triangulate_pairs` gives a 3D point per pairing with its reprojection error.
3. :func:`link` is the joint linker on 3D tracks: exactly ``n_fish`` identities; per frame
   the assignment of tracks to points minimises the distance to each track's
   constant-velocity prediction plus a penalty for changing 2D identity in a view
   (``scipy.optimize.linear_sum_assignment``: the best of all ``m!`` hypotheses).

:func:`fuse` runs them and smooths every track with :func:`zf3d.smooth.smooth_track`.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from zf3d.camera import CameraGroup, closest_point_to_rays, ray_distance
from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

DEFAULTS = {
    "gate_mm": 8.0,
    "continuity_bonus_mm": 3.0,
    "link_gate_mm": 25.0,
    "max_gap_frames": 15,
    "id_change_penalty_mm": 2.0,
    "smoother": {
        "enabled": True,
        "measurement_sigma_mm": 1.0,
        "accel_sigma_mm_s2": 3000.0,
        "robust": "huber",
        "robust_k": 1.345,
    },
}
_BIG = 1e6


def with_defaults(params: dict | None) -> dict:
    """``params`` completed with :data:`DEFAULTS` (one level deep for ``smoother``)."""
    p = {**DEFAULTS, **(params or {})}
    p["smoother"] = {**DEFAULTS["smoother"], **((params or {}).get("smoother") or {})}
    return p


def _frame_arrays(tracks: pd.DataFrame, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame candidates of one view as dense arrays.

    Returns
    -------
    xy : ndarray, shape (n_frames, n_ids, 2)
        px, NaN where an id has no row.
    ids : ndarray, shape (n_ids,)
        The 2D ids, in column order.
    """
    ids = np.sort(tracks["id"].unique())
    col = {i: c for c, i in enumerate(ids)}
    fpos = {f: r for r, f in enumerate(frames)}
    xy = np.full((len(frames), len(ids), 2), np.nan)
    rows = tracks[tracks["frame"].isin(fpos)]
    r = rows["frame"].map(fpos).to_numpy()
    c = rows["id"].map(col).to_numpy()
    xy[r, c] = rows[["x", "y"]].to_numpy(float)
    return xy, ids


def associate(
    group: CameraGroup, tracks: dict[str, pd.DataFrame], params: dict | None = None
) -> pd.DataFrame:
    """Cross-view association of 2D tracks, frame by frame.

    Parameters
    ----------
    group : CameraGroup
        Cameras, in view order; the first view is the reference.
    tracks : dict of str to DataFrame
        Per view, the 2D tracks (``frame, id, x, y``, px).
    params : dict
        ``gate_mm`` and ``continuity_bonus_mm`` (see the config schema).

    Returns
    -------
    DataFrame
        One row per matched pairing: ``frame``, ``id_<view>`` for every view (-1 where a
        view has no partner) and ``ray_mm`` (the summed ray distance to the reference).
    """
    p = with_defaults(params)
    views = group.names
    ref = views[0]
    frames = np.unique(np.concatenate([tracks[v]["frame"].to_numpy() for v in views]))
    dense = {v: _frame_arrays(tracks[v], frames) for v in views}
    # Rays of every candidate, computed once per view: (n_frames, n_ids, 3).
    rays = {}
    for v in views:
        xy, _ = dense[v]
        o, d = group[v].rays(xy.reshape(-1, 2))
        rays[v] = (o.reshape(xy.shape[0], xy.shape[1], 3), d.reshape(xy.shape[0], xy.shape[1], 3))
    rows = []
    prev: dict[str, dict[int, int]] = {v: {} for v in views[1:]}
    for fi, f in enumerate(tqdm(frames, desc="associate", unit="frame", leave=False)):
        o_r, d_r = rays[ref][0][fi], rays[ref][1][fi]
        ref_ids = dense[ref][1]
        partner = {v: np.full(len(ref_ids), -1) for v in views[1:]}
        cost_sum = np.zeros(len(ref_ids))
        for v in views[1:]:
            o_v, d_v = rays[v][0][fi], rays[v][1][fi]
            ids_v = dense[v][1]
            dist = ray_distance(o_r[:, None], d_r[:, None], o_v[None], d_v[None])
            cost = np.where(np.isfinite(dist), dist, _BIG)
            for a, b in prev[v].items():
                ia, ib = np.searchsorted(ref_ids, a), np.searchsorted(ids_v, b)
                if ia < len(ref_ids) and ib < len(ids_v) and cost[ia, ib] < p["gate_mm"]:
                    cost[ia, ib] -= p["continuity_bonus_mm"]
            cost = np.where(dist <= p["gate_mm"], cost, _BIG)
            r, c = linear_sum_assignment(cost)
            keep = cost[r, c] < _BIG
            partner[v][r[keep]] = ids_v[c[keep]]
            cost_sum[r[keep]] += dist[r[keep], c[keep]]
            prev[v] = {int(ref_ids[a]): int(ids_v[b]) for a, b in zip(r[keep], c[keep], strict=True)}
        matched = np.zeros(len(ref_ids), bool)
        for v in views[1:]:
            matched |= partner[v] >= 0
        for k in np.flatnonzero(matched):
            row = {"frame": int(f), f"id_{ref}": int(ref_ids[k]), "ray_mm": float(cost_sum[k])}
            for v in views[1:]:
                row[f"id_{v}"] = int(partner[v][k])
            rows.append(row)
    cols = ["frame", *[f"id_{v}" for v in views], "ray_mm"]
    return pd.DataFrame(rows, columns=cols)


def triangulate_pairs(
    group: CameraGroup, tracks: dict[str, pd.DataFrame], pairs: pd.DataFrame
) -> pd.DataFrame:
    """3D point of every pairing (least squares over the rays of the views that see it).

    Returns ``pairs`` with ``x, y, z`` (mm), ``n_views`` and ``reproj_px`` (mean
    reprojection error over those views).
    """
    views = group.names
    n = len(pairs)
    pix = np.full((len(views), n, 2), np.nan)
    for vi, v in enumerate(views):
        t = tracks[v].set_index(["frame", "id"])[["x", "y"]]
        key = pd.MultiIndex.from_arrays([pairs["frame"], pairs[f"id_{v}"]])
        pix[vi] = t.reindex(key).to_numpy(float)
    o, d = group.rays(pix)
    pts = closest_point_to_rays(o, d)
    err = group.reprojection_error(pts, pix)
    out = pairs.copy()
    out[["x", "y", "z"]] = pts
    out["n_views"] = np.isfinite(pix).all(-1).sum(axis=0)
    out["reproj_px"] = np.nanmean(np.where(np.isfinite(err), err, np.nan), axis=0)
    return out


def link(points: pd.DataFrame, n_fish: int, views: list[str], params: dict | None = None) -> pd.DataFrame:
    """Joint linker: give each 3D point one of ``n_fish`` identities, frame by frame.

    Parameters
    ----------
    points : DataFrame
        Output of :func:`triangulate_pairs`.
    n_fish : int
        Number of identities (never exceeded).
    views : list of str
        View names (for the ``id_<view>`` columns).
    params : dict
        ``link_gate_mm``, ``max_gap_frames``, ``id_change_penalty_mm``.

    Returns
    -------
    DataFrame
        ``points`` with an ``id`` column (0..n_fish-1); unlinked points are dropped.
    """
    p = with_defaults(params)
    idcols = [f"id_{v}" for v in views]
    last_pos = np.full((n_fish, 3), np.nan)
    last_vel = np.zeros((n_fish, 3))
    last_frame = np.full(n_fish, -(10**9))
    last_ids = np.full((n_fish, len(views)), -2)
    assigned = np.full(len(points), -1)
    by_frame = points.groupby("frame").indices
    for f in tqdm(sorted(by_frame), desc="link", unit="frame", leave=False):
        rows = by_frame[f]
        P = points[["x", "y", "z"]].to_numpy(float)[rows]
        I = points[idcols].to_numpy()[rows]
        gap = f - last_frame
        active = gap <= p["max_gap_frames"] + 1
        pred = last_pos + last_vel * gap[:, None]
        dist = np.linalg.norm(pred[:, None] - P[None], axis=-1)
        dist = np.where(np.isfinite(dist), dist, _BIG)
        changed = (last_ids[:, None, :] != I[None]) & (last_ids[:, None, :] >= 0) & (I[None] >= 0)
        cost = dist + p["id_change_penalty_mm"] * changed.sum(-1)
        # A track lost for longer than max_gap (or never started) may take any point:
        # its cost is a constant just under the gate, so active tracks take theirs first.
        cost = np.where(active[:, None], np.where(dist <= p["link_gate_mm"], cost, _BIG), p["link_gate_mm"])
        r, c = linear_sum_assignment(cost)
        keep = cost[r, c] < _BIG
        for t, k in zip(r[keep], c[keep], strict=True):
            if np.isfinite(last_pos[t]).all() and gap[t] <= p["max_gap_frames"] + 1:
                last_vel[t] = (P[k] - last_pos[t]) / gap[t]
            else:
                last_vel[t] = 0.0
            last_pos[t] = P[k]
            last_frame[t] = f
            last_ids[t] = I[k]
            assigned[rows[k]] = t
    out = points.assign(id=assigned)
    return out[out["id"] >= 0].reset_index(drop=True)


def fuse(
    group: CameraGroup,
    tracks: dict[str, pd.DataFrame],
    n_fish: int,
    fps: float,
    params: dict | None = None,
) -> pd.DataFrame:
    """2D tracks of every view to smoothed 3D tracks.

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

    Returns
    -------
    DataFrame
        ``frame, id, x, y, z`` (mm), ``vx, vy, vz`` (mm/s), ``sigma_mm`` (smoother
        position std), ``n_views`` (views of the raw measurement, 0 = bridged by the motion
        prior), ``reproj_px`` (reprojection error of the raw measurement), ``ray_mm``.
    """
    from zf3d.smooth import smooth_track  # the only gtsam user

    p = with_defaults(params)
    if len(group) < 2:
        raise Zf3dError("fuse3d needs at least two calibrated views")
    missing = [v for v in group.names if v not in tracks]
    if missing:
        raise Zf3dError(f"fuse3d: no 2D tracks for view(s) {missing}")
    pairs = associate(group, tracks, p)
    if pairs.empty:
        raise Zf3dError(
            "fuse3d: no cross-view pairing within gate_mm="
            f"{p['gate_mm']} mm in any frame; check the calibration or raise fuse3d.gate_mm"
        )
    pts = triangulate_pairs(group, tracks, pairs)
    linked = link(pts, n_fish, group.names, p)
    out = []
    sm = p["smoother"]
    for fid, g in tqdm(linked.groupby("id"), desc="smooth", unit="fish", leave=False):
        g = g.sort_values("frame")
        frames = np.arange(g["frame"].min(), g["frame"].max() + 1)
        dense = g.set_index("frame").reindex(frames)
        meas = dense[["x", "y", "z"]].to_numpy(float)
        if sm["enabled"]:
            res = smooth_track(
                meas,
                fps,
                measurement_sigma_mm=sm["measurement_sigma_mm"],
                accel_sigma_mm_s2=sm["accel_sigma_mm_s2"],
                robust=sm["robust"],
                robust_k=sm["robust_k"],
            )
            pos, vel, sig = res.positions, res.velocities, res.sigma
        else:
            pos = meas
            vel = np.gradient(meas, 1.0 / fps, axis=0) if len(meas) > 1 else np.zeros_like(meas)
            sig = np.full(len(meas), np.nan)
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
                "sigma_mm": sig,
                "n_views": dense["n_views"].fillna(0).astype(int).to_numpy(),
                "reproj_px": dense["reproj_px"].to_numpy(float),
                "ray_mm": dense["ray_mm"].to_numpy(float),
            }
        )
        out.append(df)
    res = pd.concat(out, ignore_index=True).sort_values(["frame", "id"]).reset_index(drop=True)
    log.info(
        "fused %d views: %d pairings, %d 3D rows for %d ids, median reprojection %.2f px",
        len(group),
        len(pairs),
        len(res),
        res["id"].nunique(),
        float(np.nanmedian(res["reproj_px"])) if res["reproj_px"].notna().any() else float("nan"),
    )
    return res

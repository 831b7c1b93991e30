"""Prototype: one particle filter per fish in 3D, weighted by both views' images at once.

``stereo_switches.py`` found that most 3D identity switches of synthetic stereo come where
one view kept the two fish apart: the 2D tracks of the other view, inside blobs of
several fish, hand the fusion wrong ids and positions. This prototype tests the
alternative the paper's conclusion points to: track in 3D directly. Each fish is a
particle filter over its 3D position and velocity (white-noise acceleration, mm per
frame); a particle's body (the fish's length and width, along its velocity) is projected
into every view as an ellipse, and its weight is the product over the views of the
paper's eq. (8): the share of the ellipse's sample points on foreground, a point that the
other fish's predicted ellipses also cover counting 1 / (1 + their number). A fish
merged with others in one view is still told apart by the other view, with no pairing
step.

Not part of the workflow: a measurement of the idea. Initial positions, velocities and
body sizes come from the workflow's own 3D tracks (``zf3d.fuse3d.fuse`` on the cached 2D
tracks) at the first frame; everything after that from the videos. Scores with
``zf3d.evaluate`` at 10 mm against the 3D truth, next to the fused tracks' score.

Usage::

    python benchmarks/track3d_prototype.py DIR [--tracker-seed 0] [--seed 0] [--particles 500] [--power 8]
        [--frames N] [--sigma-a 0.5]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
FPS = 30.0  # make_experiment's default


def body_ellipses(cam, pos, heading, length, width):
    """Projected body ellipses of particles.

    Parameters
    ----------
    cam : zf3d.camera.Camera
    pos, heading : ndarray, shape (n, P, 3)
        Centres (mm) and unit body directions.
    length, width : ndarray, shape (n,)
        Body size, mm.

    Returns
    -------
    centre : ndarray, shape (n, P, 2), px
    major, minor : ndarray, shape (n,), px (full axes, median over the particles)
    angle : ndarray, shape (n, P), deg
    """
    n, P, _ = pos.shape
    half = (0.5 * length)[:, None, None] * heading
    c = cam.project(pos.reshape(-1, 3)).reshape(n, P, 2)
    h = cam.project((pos + half).reshape(-1, 3)).reshape(n, P, 2)
    t = cam.project((pos - half).reshape(-1, 3)).reshape(n, P, 2)
    d = h - t
    angle = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    depth = np.linalg.norm(pos - cam.center, axis=-1)
    major = np.median(np.linalg.norm(d, axis=-1), axis=1)
    minor = np.median(width[:, None] * cam.K[0, 0] / depth, axis=1)
    return c, np.maximum(major, minor), minor, angle


def coverage(labels, centre, major, minor, angle, unit, others):
    """Per particle, the share of its ellipse on foreground (eq. 8), shared points discounted.

    Returns that share (n, P) and the share on foreground that no other fish covers.
    ``others``: per fish, the other fish's predicted ellipses ``(centres (J, 2), cos, sin,
    half_major, half_minor)``.
    """
    from zf3d.kernels import ellipse_cover_counts, ellipse_labels

    lab, pts = ellipse_labels(centre, major, minor, angle, unit, labels, points=True)
    fg = (lab > 0).astype(np.float64)
    n, P, m = lab.shape
    share = np.ones_like(fg)
    for i in range(n):
        c, co, si, ha, hb = others[i]
        if not len(c):
            continue
        on = fg[i] > 0
        if not on.any():
            continue
        q = pts[i][on]
        k = ellipse_cover_counts(q[:, 0], q[:, 1], c, co, si, ha, hb)
        s = np.ones((P, m))
        s[on] = 1.0 / (1.0 + k)
        share[i] = s
    return (fg * share).mean(axis=2), (fg * (share == 1.0)).mean(axis=2)


def headings(vel, fallback, min_speed):
    """Unit body directions (n, P, 3): along the velocity, else the fish's last heading."""
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    u = vel / np.maximum(speed, 1e-9)
    return np.where(speed > min_speed, u, fallback[:, None, :])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", type=Path)
    ap.add_argument("--tracker-seed", type=int, default=0, help="cached 2D tracks for the start")
    ap.add_argument("--seed", type=int, default=0, help="the filter's random generator")
    ap.add_argument("--particles", type=int, default=500)
    ap.add_argument("--frames", type=int, default=0, help="0: all")
    ap.add_argument("--sigma-a", type=float, default=0.5, help="mm/frame^2")
    ap.add_argument("--sigma-p", type=float, default=0.3, help="mm per frame")
    ap.add_argument("--sigma-h", type=float, default=0.15, help="heading noise per frame, rad")
    ap.add_argument("--power", type=float, default=8.0, help="weight = coverage ** power")
    ap.add_argument("--min-speed", type=float, default=0.3, help="mm/frame, for the heading")
    ap.add_argument("--points", type=int, default=48, help="sample points per ellipse")
    ap.add_argument("--out", type=Path, help="also write the 3D tracks here")
    ap.add_argument(
        "--lost-cover", type=float, default=0.2, help="a fish is lost below this in a view"
    )
    ap.add_argument("--lost-frames", type=int, default=3, help="... for this many frames")
    ap.add_argument("--gate-mm", type=float, default=5.0, help="blob pairing ray distance")
    ap.add_argument(
        "--stitch-mm",
        type=float,
        default=0.0,
        help="re-decide identities across encounters closer than this (zf3d.stitch); 0: off",
    )
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    from scipy.optimize import linear_sum_assignment

    from zf3d.camera import closest_point_to_rays
    from zf3d.detect import detect_frame
    from zf3d.evaluate import evaluate
    from zf3d.fuse3d import associate, fuse
    from zf3d.io.calibration import read_calibration
    from zf3d.io.video import FrameSource
    from zf3d.track2d import (
        DEFAULTS,
        MAX_FOREGROUND,
        sample_model,
        systematic_resample,
        unit_disc_points,
    )

    exp = a.experiment
    group = read_calibration(exp / "gt" / "cameras.yaml")
    gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
    n = int(gt["id"].nunique())
    tracks2d = {
        v: pd.read_csv(exp / f"tracks2d_seed{a.tracker_seed}" / f"{v}.csv") for v in group.names
    }
    fused = fuse(group, tracks2d, n, FPS, {})
    counts = fused.groupby("frame")["id"].nunique()
    if not (counts == n).any():
        raise SystemExit(f"no frame of the fused tracks has all {n} fish")
    f0 = int(counts.index[(counts == n).to_numpy()][0])  # the first frame with every fish
    start = fused[fused["frame"] == f0].sort_values("id")

    # Body sizes: the top view's ellipses of each fish alone in its blob, at its depth.
    top = group.names[0]
    cam_t = group.cameras[0]
    t2 = tracks2d[top]
    length, width = np.zeros(n), np.zeros(n)
    for k, r in enumerate(start.itertuples()):
        rows = t2[(t2["id"] == getattr(r, f"id_{top}")) & (t2["n_in_blob"] == 1)]
        rows = rows[rows["frame"] < f0 + 100]
        depth = float(np.linalg.norm(np.array([r.x, r.y, r.z]) - cam_t.center))
        length[k] = np.median(rows["major"]) * depth / cam_t.K[0, 0]
        width[k] = np.median(rows["minor"]) * depth / cam_t.K[0, 0]
    length = np.where(np.isfinite(length), length, np.nanmedian(length))
    width = np.where(np.isfinite(width), width, np.nanmedian(width))

    # Each view's background model, as track2d builds it.
    p2 = dict(DEFAULTS)
    models = []
    for v in group.names:
        src = FrameSource(exp / "videos" / f"{v}.mp4")
        pv, bg, _ = sample_model(src.sample(int(p2["background_frames"])), p2, n)
        models.append((src, pv, np.clip(np.rint(bg), 0, 255).astype(np.uint8)))

    rng = np.random.default_rng(a.seed)
    P = a.particles
    pos = np.repeat(start[["x", "y", "z"]].to_numpy(float)[:, None], P, axis=1)
    vel = np.repeat(start[["vx", "vy", "vz"]].to_numpy(float)[:, None] / FPS, P, axis=1)
    head = headings(vel[:, 0], np.tile([1.0, 0.0, 0.0], (n, 1)), a.min_speed)[:, 0]
    hd = np.repeat(head[:, None], P, axis=1)  # each particle's body direction
    unit = unit_disc_points(a.points)
    rows = []
    est_pos = pos[:, 0].copy()
    iters = [iter(m[0]) for m in models]
    low = np.zeros(n, int)  # frames in a row a fish has been lost
    n_restart = 0
    t0 = time.perf_counter()
    for f, frames in enumerate(zip(*iters, strict=False)):
        if a.frames and f >= a.frames:
            break
        if f < f0:
            continue
        if f > f0:
            vel = vel + rng.normal(0.0, a.sigma_a, vel.shape)
            pos = pos + vel + rng.normal(0.0, a.sigma_p, pos.shape)
            hd = hd + rng.normal(0.0, a.sigma_h, hd.shape)
            hd /= np.linalg.norm(hd, axis=-1, keepdims=True)
        w = np.ones((n, P))
        covs, owns, blobs_v, labels_v = [], [], [], []
        pred_pos = pos.mean(axis=1)
        pred_head = head[:, None]
        for cam, frame, (_, pv, bg) in zip(group.cameras, frames, models, strict=True):
            _, labels, blobs, _ = detect_frame(
                frame, bg, pv["polarity"], pv["threshold"], pv["min_area_px"], MAX_FOREGROUND
            )
            blobs_v.append(blobs)
            labels_v.append(labels)
            c, major, minor, angle = body_ellipses(cam, pos, hd, length, width)
            pc, pmaj, pmin, pang = body_ellipses(cam, pred_pos[:, None], pred_head, length, width)
            th = np.radians(pang[:, 0])
            others = []
            for i in range(n):
                o = np.arange(n) != i
                others.append(
                    (pc[o, 0], np.cos(th[o]), np.sin(th[o]), 0.5 * pmaj[o], 0.5 * pmin[o])
                )
            cov, own = coverage(labels.astype(np.int32), c, major, minor, angle, unit, others)
            w *= (cov + 1e-3) ** a.power
            covs.append(cov)
            owns.append(own)
        w /= w.sum(axis=1, keepdims=True)
        est_pos = (w[..., None] * pos).sum(axis=1)
        # the heavier particles' axis, its sign aligned with the current heading
        sgn = np.sign(np.einsum("npk,nk->np", hd, head))
        hmean = (w[..., None] * hd * np.where(sgn == 0, 1.0, sgn)[..., None]).sum(axis=1)
        head = hmean / np.maximum(np.linalg.norm(hmean, axis=1, keepdims=True), 1e-9)
        # A fish whose particles cover little foreground in some view for several frames,
        # or that sits on another fish (the lighter of the two), is lost: it re-starts on
        # a pairing of blobs that no fish explains.
        est_cov = np.stack([(w * c).sum(axis=1) for c in covs])  # (views, n)
        est_own = np.stack([(w * c).sum(axis=1) for c in owns])
        # no foreground in a view, or only other fish's in every view (a ghost)
        lost = (est_cov.min(axis=0) < a.lost_cover) | (est_own.max(axis=0) < a.lost_cover)
        dd = np.linalg.norm(est_pos[:, None] - est_pos[None], axis=-1)
        np.fill_diagonal(dd, np.inf)
        strength = est_cov.min(axis=0)
        for i, j in zip(*np.nonzero(dd < 2.0), strict=True):
            if i < j:
                lost[i if strength[i] < strength[j] else j] = True
        low = np.where(lost, low + 1, 0)
        out = np.flatnonzero(low >= a.lost_frames)
        if out.size:
            keep = np.setdiff1d(np.arange(n), out)
            free = []
            for cam, blobs, labels in zip(group.cameras, blobs_v, labels_v, strict=True):
                h, wd = labels.shape
                ok = np.ones(len(blobs), bool)
                if keep.size:
                    uv = np.rint(cam.project(est_pos[keep])).astype(int)
                    inside = (uv[:, 0] >= 0) & (uv[:, 0] < wd) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
                    lab = labels[uv[inside, 1], uv[inside, 0]]
                    ok[lab[lab > 0] - 1] = False  # blobs a tracked fish lies in
                free.append(np.column_stack([blobs["x"], blobs["y"]])[ok])
            pairs = associate(group, free, a.gate_mm) if all(len(x) for x in free) else []
            if len(pairs):
                pairs = pairs[(pairs >= 0).all(axis=1)]
            if len(pairs):
                o_d = [group.cameras[v].rays(free[v][pairs[:, v]]) for v in range(len(free))]
                o = np.stack([x[0] for x in o_d])
                d = np.stack([x[1] for x in o_d])
                pts = closest_point_to_rays(o, d)
                cost = np.linalg.norm(est_pos[out][:, None] - pts[None], axis=-1)
                r, c = linear_sum_assignment(cost)
                for i, k in zip(out[r], c, strict=True):
                    pos[i] = pts[k] + rng.normal(0.0, 1.0, (P, 3))
                    vel[i] = rng.normal(0.0, a.sigma_a, (P, 3))
                    u = rng.normal(0.0, 1.0, (P, 3))
                    hd[i] = u / np.linalg.norm(u, axis=1, keepdims=True)
                    w[i] = 1.0 / P
                    est_pos[i] = pts[k]
                    low[i] = 0
                    n_restart += 1
        for i in range(n):
            rows.append((f, i, *est_pos[i]))
        idx = systematic_resample(w, rng)
        pos = np.take_along_axis(pos, idx[..., None], axis=1)
        vel = np.take_along_axis(vel, idx[..., None], axis=1)
        hd = np.take_along_axis(hd, idx[..., None], axis=1)
    dt = time.perf_counter() - t0
    res = pd.DataFrame(rows, columns=["frame", "id", "x", "y", "z"])
    if a.stitch_mm > 0:
        from zf3d.stitch import stitch

        xyz = res[["x", "y", "z"]].to_numpy().reshape(-1, n, 3)
        d = np.linalg.norm(xyz[:, :, None] - xyz[:, None], axis=-1)
        d[:, np.arange(n), np.arange(n)] = np.inf
        alone = (d.min(axis=2) >= a.stitch_mm).ravel()
        df = res.assign(n_in_blob=np.where(alone, 1, 2), coasting=False, major=np.nan)
        res = stitch(df, None, ("x", "y", "z"), complete=True, filtered=True)[
            ["frame", "id", "x", "y", "z"]
        ]
    if a.out:
        res.to_csv(a.out, index=False)
    last = int(res["frame"].max())
    gt_r = gt[(gt["frame"] >= f0) & (gt["frame"] <= last)]
    fu = fused[(fused["frame"] >= f0) & (fused["frame"] <= last)]
    m3 = evaluate(res, gt_r, 10.0)
    mf = evaluate(fu, gt_r, 10.0)
    print(
        f"{exp.name}, frames {f0}-{last}, {P} particles, sigma_a {a.sigma_a} mm/frame^2, "
        f"seed {a.seed}; {len(res) / n / dt:.1f} frames/s; {n_restart} re-starts"
    )
    print("| tracks | MOTA | IDF1 | ID switches | RMSE (mm) |")
    print("|---|---|---|---|---|")
    for name, m in (("3D particle filter (prototype)", m3), ("fuse3d (2D tracks)", mf)):
        print(
            f"| {name} | {m['mota']:.3f} | {m['idf1']:.3f} | {m['num_switches']} "
            f"| {m['rmse']:.2f} |"
        )


if __name__ == "__main__":
    main()

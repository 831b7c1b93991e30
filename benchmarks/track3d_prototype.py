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
    ap.add_argument("--points", type=int, default=48, help="sample points per ellipse")
    ap.add_argument("--out", type=Path, help="also write the 3D tracks here")
    ap.add_argument(
        "--lost-cover", type=float, default=0.2, help="a fish is lost below this in a view"
    )
    ap.add_argument("--lost-frames", type=int, default=3, help="... for this many frames")
    ap.add_argument(
        "--gate-mm", type=float, default=5.0, help="re-start: ray distance of free foreground"
    )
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

    from zf3d.evaluate import evaluate
    from zf3d.fuse3d import fuse
    from zf3d.io.calibration import read_calibration
    from zf3d.io.video import FrameSource
    from zf3d.track3d import label_stream, track_labels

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

    rng = np.random.default_rng(a.seed)
    params = {
        "particles": a.particles,
        "power": a.power,
        "sigma_a_mm": a.sigma_a,
        "sigma_p_mm": a.sigma_p,
        "sigma_heading_rad": a.sigma_h,
        "points": a.points,
        "lost_cover": a.lost_cover,
        "lost_frames": a.lost_frames,
        "gate_mm": a.gate_mm,
    }

    def label_frames():
        # every view's label images as the workflow's track3d stage detects them
        sources = [FrameSource(exp / "videos" / f"{v}.mp4") for v in group.names]
        for f, labels in enumerate(label_stream(sources, None, n)):
            if a.frames and f >= a.frames:
                return
            if f >= f0:
                yield labels

    t0 = time.perf_counter()
    res = track_labels(
        group,
        label_frames(),
        start[["x", "y", "z"]].to_numpy(float),
        start[["vx", "vy", "vz"]].to_numpy(float) / FPS,
        length,
        width,
        params,
        rng,
        first_frame=f0,
    )
    dt = time.perf_counter() - t0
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
        f"{exp.name}, frames {f0}-{last}, {a.particles} particles, sigma_a {a.sigma_a} mm/frame^2, "
        f"seed {a.seed}; {len(res) / n / dt:.1f} frames/s"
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

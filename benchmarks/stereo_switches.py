"""Where the 3D identity switches of synthetic stereo happen: how far apart the views kept the fish.

``switch_oracle.py --experiments`` shows that a tracker that follows every fish exactly
wherever its true centre is at least 10 px from the other's in either view makes no
wrong identity decision on the 10-fish, 1800-frame recording. This script asks where the
fused 3D tracks lose identities instead. For each ID switch of the 3D tracks
(:func:`zf3d.fuse3d.fuse` on the cached 2D tracks, motmetrics at ``--match-mm``) it takes
the truth fish and the fish its new hypothesis followed before (``switch_geometry.py``'s
rule), and over the ``--window`` frames before the switch the *better view's* distance
between their true 2D centres (the larger of the two views' distances, each frame); it
reports that distance's minimum. A switch after a minimum of 20 px or more came where one
view had the two fish clearly apart all along: an identity the views carried and the
fusion lost, not an ambiguity of the images.

Input: experiment folders of ``stereo_sets.py``'s cache (``gt/``, ``tracks2d_seed<K>/``),
true cameras (``gt/cameras.yaml``). Prints a Markdown table.

Usage::

    python benchmarks/stereo_switches.py DIR [DIR ...] [--tracker-seeds 0 1 2] [--fps 30]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
BINS_PX = (0.0, 10.0, 20.0, 40.0, np.inf)


def switch_distances(res, gt, gt2d: dict, match_mm: float, window: int) -> list:
    """Per 3D switch: the better view's smallest distance (px) to the fish followed before.

    ``None`` for a switch whose hypothesis followed no other fish in the 300 frames before
    (a track re-acquired).
    """
    from zf3d.evaluate import accumulate

    ev = accumulate(res[["frame", "id", "x", "y", "z"]], gt, match_mm).mot_events.reset_index()
    matched = ev[ev["Type"].isin(["MATCH", "SWITCH"])]
    follows = {(int(r.FrameId), r.HId): int(r.OId) for r in matched.itertuples()}
    pos = {v: g.set_index(["id", "frame"])[["x", "y"]] for v, g in gt2d.items()}
    out = []
    for r in ev[ev["Type"] == "SWITCH"].itertuples():
        f, o, h = int(r.FrameId), int(r.OId), r.HId
        before = [follows.get((k, h)) for k in range(f - 1, max(f - 300, -1), -1)]
        before = [b for b in before if b is not None and b != o]
        if not before:
            out.append(None)
            continue
        q = before[0]
        frames = np.arange(max(f - window, 0), f + 1)
        best = np.full(len(frames), -np.inf)
        for p in pos.values():
            d = p.loc[o].reindex(frames).to_numpy() - p.loc[q].reindex(frames).to_numpy()
            best = np.fmax(best, np.linalg.norm(d, axis=1))
        out.append(float(np.nanmin(best)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiments", nargs="+", type=Path)
    ap.add_argument("--tracker-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--fps", type=float, default=30.0, help="make_experiment's default")
    ap.add_argument("--match-mm", type=float, default=10.0)
    ap.add_argument("--window", type=int, default=120, help="frames before a switch")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    from zf3d.evaluate import evaluate
    from zf3d.fuse3d import fuse
    from zf3d.io.calibration import read_calibration

    labels = [f"{lo:g}-{hi:g} px" for lo, hi in zip(BINS_PX[:-1], BINS_PX[1:], strict=True)]
    print(
        f"3D switches by the better view's closest approach over the {a.window} frames "
        f"before (motmetrics at {a.match_mm:g} mm)\n"
    )
    print(
        f"| recording | tracker seed | MOTA / IDF1 | switches | {' | '.join(labels)} | re-acquired |"
    )
    print("|---|---|---|---|" + "---|" * len(labels) + "---|")
    totals = np.zeros(len(labels) + 1, int)
    for exp in a.experiments:
        group = read_calibration(exp / "gt" / "cameras.yaml")
        gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
        gt2d = {v: pd.read_csv(exp / "gt" / "tracks2d" / f"{v}.csv") for v in group.names}
        for seed in a.tracker_seeds:
            d2 = exp / f"tracks2d_seed{seed}"
            if not d2.is_dir():
                raise SystemExit(f"{d2} is absent: run stereo_sets.py with this cache first")
            tracks = {v: pd.read_csv(d2 / f"{v}.csv") for v in group.names}
            res = fuse(group, tracks, int(gt["id"].nunique()), a.fps, {})
            m = evaluate(res, gt, a.match_mm)
            dist = switch_distances(res, gt, gt2d, a.match_mm, a.window)
            known = np.array([d for d in dist if d is not None])
            counts = np.histogram(known, bins=BINS_PX)[0] if known.size else np.zeros(len(labels))
            row = [*map(int, counts), sum(d is None for d in dist)]
            totals += row
            print(
                f"| {exp.name} | {seed} | {m['mota']:.3f} / {m['idf1']:.3f} | {len(dist)} | "
                + " | ".join(map(str, row))
                + " |",
                flush=True,
            )
    print(f"| all | | | {totals.sum()} | " + " | ".join(map(str, totals)) + " |")


if __name__ == "__main__":
    main()

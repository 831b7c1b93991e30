"""Where the 2D tracker's identity switches happen: the truth geometry of each swapped pair.

``benchmarks/stitch_oracle.py`` showed that exact tracklet ends do not remove the switches
of the synthetic 10-fish top views: they are decided inside merges. This script asks what
those merges look like in the truth. Every ID switch of a stitched ``track_source`` run
(motmetrics at 8 px) names a truth fish and the fish its new hypothesis followed before;
for that pair it takes their last encounter before the switch (a run of frames with their
true 2D centres within ``--near`` px) and reports the closest approach (px), the heading
difference there (deg) and their depth difference there (mm, from the 3D truth). Fish
whose centres pass within a few px of each other with headings a few degrees apart lie
one above the other in the image: only their motion and apparent size (fish length, and
depth through the perspective) tell them apart.

It also counts, in the truth alone, the encounters of every pair that come that close
(closest approach below 5 px, below 10 px) per 1000 fish-frames: the number of such
decisions a 2D tracker faces.

Sets: synthetic top views (:func:`zf3d.synth.make_experiment`, mono, no boards, 640 x 512),
``--videos`` videos of ``--fish`` fish from synthetic seed ``--seed``, tracker seeds 0 ..
``--seeds`` - 1.

Usage::

    python benchmarks/switch_geometry.py [--fish 10] [--videos 2] [--seeds 3] [--frames 600]
        [--near 45] [--workers 2]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
MATCH_PX = 8.0
BINS_PX = (0.0, 5.0, 10.0, 20.0, np.inf)  # closest-approach classes of the table


def encounters(xy: np.ndarray, a: int, b: int, near: float) -> list[tuple[int, int]]:
    """Runs ``(start, stop)`` of frames where fish ``a`` and ``b`` are within ``near`` px.

    ``xy`` has shape (n_frames, n_fish, 2), px.
    """
    close = np.linalg.norm(xy[:, a] - xy[:, b], axis=1) < near
    edges = np.flatnonzero(np.diff(np.r_[0, close.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _make(job: tuple) -> str:
    from zf3d.synth import make_experiment

    root, fish, frames, seed = job
    out = Path(root) / f"fish{fish}_seed{seed}"
    if not (out / "gt").is_dir():
        make_experiment(out, fish=fish, frames=frames, mono=True, seed=seed, n_boards=0)
    return str(out)


def _truth(exp: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D centres (F, n, 2) px, headings (F, n) deg, 3D depth along the top camera (F, n) mm."""
    g2 = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv").sort_values(["frame", "id"])
    g3 = pd.read_csv(exp / "gt" / "tracks3d.csv").sort_values(["frame", "id"])
    n = g2["id"].nunique()
    xy = g2[["x", "y"]].to_numpy(float).reshape(-1, n, 2)
    angle = g2["angle"].to_numpy(float).reshape(-1, n)
    depth = g3["z"].to_numpy(float).reshape(-1, n)  # world = the top camera's frame
    return xy, angle, depth


def _switches(job: tuple) -> tuple[str, int, list[tuple]]:
    from zf3d.evaluate import accumulate
    from zf3d.io.video import FrameSource
    from zf3d.track2d import track_source

    exp, fish, seed, near = job
    exp = Path(exp)
    out = track_source(FrameSource(exp / "videos" / "top.mp4"), fish, {"seed": seed})
    gt = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv")[["frame", "id", "x", "y"]]
    ev = accumulate(out[["frame", "id", "x", "y"]], gt, MATCH_PX).mot_events.reset_index()
    matched = ev[ev["Type"].isin(["MATCH", "SWITCH"])]
    follows = {(int(r.FrameId), r.HId): int(r.OId) for r in matched.itertuples()}
    xy, angle, depth = _truth(exp)
    rows = []
    for r in ev[ev["Type"] == "SWITCH"].itertuples():
        f, o, h = int(r.FrameId), int(r.OId), r.HId
        before = [follows.get((k, h)) for k in range(f - 1, max(f - 300, -1), -1)]
        before = [b for b in before if b is not None and b != o]
        if not before:  # the hypothesis had no other fish before: a track re-acquired
            rows.append((f, None, None, None, None))
            continue
        p = before[0]
        runs = [(s, e) for s, e in encounters(xy[: f + 1], o, p, near) if s <= f]
        if not runs:
            rows.append((f, np.inf, None, None, None))
            continue
        s, e = runs[-1]
        d = np.linalg.norm(xy[s:e, o] - xy[s:e, p], axis=1)
        k = s + int(np.argmin(d))
        dh = abs((angle[k, o] - angle[k, p] + 180.0) % 360.0 - 180.0)
        dh = min(dh, 180.0 - dh)  # the ellipse axis: head and tail alike
        rows.append((f, float(d.min()), float(dh), abs(depth[k, o] - depth[k, p]), e - s))
    return exp.name, seed, rows


def _truth_encounters(exp: str, near: float) -> tuple[int, int, int]:
    xy, _, _ = _truth(Path(exp))
    n = xy.shape[1]
    under5 = under10 = 0
    for a in range(n):
        for b in range(a + 1, n):
            for s, e in encounters(xy, a, b, near):
                m = float(np.linalg.norm(xy[s:e, a] - xy[s:e, b], axis=1).min())
                under5 += m < 5.0
                under10 += m < 10.0
    return under5, under10, xy.shape[0] * n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fish", type=int, default=10)
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed of the first video")
    ap.add_argument("--seeds", type=int, default=3, help="tracker seeds 0 .. N-1")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--near", type=float, default=45.0, help="encounter distance, px")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(a.workers) as ex:
        sets = [(tmp, a.fish, a.frames, a.seed + v) for v in range(a.videos)]
        exps = list(ex.map(_make, sets))
        jobs = [(e, a.fish, s, a.near) for e in exps for s in range(a.seeds)]
        res = list(ex.map(_switches, jobs))
        truth = [_truth_encounters(e, a.near) for e in exps]
    print(
        f"2D identity switches by the truth geometry of the swapped pair, `python "
        f"benchmarks/switch_geometry.py --fish {a.fish} --videos {a.videos} --seed {a.seed} "
        f"--seeds {a.seeds} --frames {a.frames} --near {a.near:g}` (switches at {MATCH_PX:g} "
        "px; the pair's last encounter before the switch)\n"
    )
    rows = [r for _, _, rs in res for r in rs]
    paired = [r for r in rows if r[1] is not None and np.isfinite(r[1])]
    print("| closest approach (px) | switches | median heading difference (deg) | "
          "median depth difference (mm) | median encounter (frames) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for lo, hi in zip(BINS_PX[:-1], BINS_PX[1:], strict=True):
        sel = [r for r in paired if lo <= r[1] < hi]
        if not sel:
            print(f"| {lo:g}-{hi:g} | 0 | | | |")
            continue
        med = np.median(np.array([r[2:] for r in sel], float), axis=0)
        print(f"| {lo:g}-{hi:g} | {len(sel)} | {med[0]:.0f} | {med[1]:.0f} | {med[2]:.0f} |")
    other = len(rows) - len(paired)
    print(f"| no encounter / re-acquired | {other} | | | |")
    n5, n10, ff = (sum(col) for col in zip(*truth, strict=True))
    runs = len(res)
    print(
        f"\n{len(rows)} switches in {runs} runs ({1000 * len(rows) / (ff * a.seeds):.1f} per 1000 "
        f"fish-frames). In the truth: {n5} encounters closer than 5 px and {n10} closer than "
        f"10 px in {ff} fish-frames ({1000 * n5 / ff:.1f} and {1000 * n10 / ff:.1f} per 1000)."
    )


if __name__ == "__main__":
    main()

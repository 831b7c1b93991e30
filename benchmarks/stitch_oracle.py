"""How far the 2D stitch's identity decisions are from what exact tracklet ends would give.

The stitch (:mod:`zf3d.stitch`) re-decides which tracklet (a run of a fish alone in its
blob) continues which after a merge, from the positions and velocities at the tracklet
ends. This script asks whether noise in those ends is what limits it. Each online run
(``track_source`` with stitching off) is stitched twice: as it is, and with every confident
row (:func:`zf3d.stitch.confident`) moved onto the truth point it matches (per-frame
Hungarian, 8 px). Both results are scored on the tracker's own positions, with their ids
(motmetrics at 8 px). If the exact ends change few decisions, the remaining switches come
from the motion itself: fish that change course while they are merged.

Sets: synthetic top views (:func:`zf3d.synth.make_experiment`, mono, no boards, 640 x 512
unless ``--size``), ``--videos`` videos of ``--fish`` fish from synthetic seed ``--seed``,
tracker seeds 0 .. ``--seeds`` - 1. ``--stitch`` takes stitch parameters (JSON), e.g.
``'{"max_group": 0}'`` to re-decide the links after merges of any size too.

Usage::

    python benchmarks/stitch_oracle.py [--fish 10] [--videos 2] [--seeds 3] [--frames 600]
        [--stitch '{}'] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

REPO = Path(__file__).resolve().parents[1]
MATCH_PX = 8.0


def truth_points(df: pd.DataFrame, gt: pd.DataFrame) -> np.ndarray:
    """The truth point (x, y; px) each row matches in its frame, shape (len(df), 2); NaN if
    none within :data:`MATCH_PX` (per-frame Hungarian on the distance)."""
    out = np.full((len(df), 2), np.nan)
    xy = df[["x", "y"]].to_numpy(float)
    by_frame = {f: g[["x", "y"]].to_numpy(float) for f, g in gt.groupby("frame")}
    for f, idx in df.groupby("frame").indices.items():
        g = by_frame.get(f)
        if g is None:
            continue
        d = np.linalg.norm(xy[idx][:, None] - g[None], axis=-1)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < MATCH_PX
        out[idx[r[ok]]] = g[c[ok]]
    return out


def _make(job: tuple) -> str:
    from zf3d.synth import make_experiment

    root, fish, frames, seed, size = job
    out = Path(root) / f"fish{fish}_seed{seed}"
    if not (out / "gt").is_dir():
        make_experiment(
            out, fish=fish, frames=frames, mono=True, seed=seed, image_size=size, n_boards=0
        )
    return str(out)


def _judge(job: tuple) -> tuple:
    from zf3d import stitch as st
    from zf3d.evaluate import evaluate
    from zf3d.io.video import FrameSource
    from zf3d.track2d import track_source

    exp, fish, tracker_seed, stitch_params = job
    exp = Path(exp)
    online = track_source(
        FrameSource(exp / "videos" / "top.mp4"),
        fish,
        {"seed": tracker_seed, "stitch": {"enabled": False}},
    )
    online = online.sort_values(["frame", "id"]).reset_index(drop=True)
    online["_row"] = np.arange(len(online))
    gt = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv")[["frame", "id", "x", "y"]]
    p = st.params_with_defaults(stitch_params)
    truth = truth_points(online, gt)
    moved = st.confident(online) & np.isfinite(truth).all(axis=1)
    exact = online.copy()
    exact.loc[moved, ["x", "y"]] = truth[moved]
    shift = float(
        np.median(np.linalg.norm(online[["x", "y"]].to_numpy()[moved] - truth[moved], axis=1))
    )
    scores = {}
    for name, out in (("online", online), ("stitched", st.stitch(online, p)),
                      ("stitched, exact ends", st.stitch(exact, p))):  # fmt: skip
        ids = out.set_index("_row")["id"].reindex(online["_row"]).to_numpy()
        m = evaluate(online.assign(id=ids)[["frame", "id", "x", "y"]], gt, MATCH_PX)
        scores[name] = (m["idf1"], m["num_switches"])
    return exp.name, tracker_seed, len(gt), int(moved.sum()), shift, scores


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fish", type=int, default=10)
    ap.add_argument("--videos", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed of the first video")
    ap.add_argument("--seeds", type=int, default=3, help="tracker seeds 0 .. N-1")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--size", default="640x512", help="image size, WIDTHxHEIGHT")
    ap.add_argument("--stitch", default="{}", help="stitch parameters (JSON)")
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    try:
        size = tuple(int(v) for v in a.size.lower().split("x"))
        stitch_params = json.loads(a.stitch)
    except ValueError as exc:
        raise SystemExit(f"--size {a.size!r} / --stitch {a.stitch!r}: {exc}") from None
    with tempfile.TemporaryDirectory() as tmp, ProcessPoolExecutor(a.workers) as ex:
        sets = [(tmp, a.fish, a.frames, a.seed + v, size) for v in range(a.videos)]
        exps = list(ex.map(_make, sets))
        jobs = [(e, a.fish, s, stitch_params) for e in exps for s in range(a.seeds)]
        res = list(ex.map(_judge, jobs))
    print(
        f"2D stitch with exact tracklet ends, `python benchmarks/stitch_oracle.py --fish {a.fish} "
        f"--videos {a.videos} --seed {a.seed} --seeds {a.seeds} --frames {a.frames} --size "
        f"{a.size} --stitch '{json.dumps(stitch_params)}'`; IDF1 / ID switches at {MATCH_PX:g} px\n"
    )
    names = list(res[0][5])
    print("| video | tracker seed | rows moved (median shift, px) | " + " | ".join(names) + " |")
    print("|---|---|---|" + "---|" * len(names))
    total = {k: [0.0, 0] for k in names}
    fish_frames = 0
    for video, seed, n_gt, moved, shift, scores in res:
        cells = " | ".join(f"{scores[k][0]:.3f} / {scores[k][1]}" for k in names)
        print(f"| {video} | {seed} | {moved} ({shift:.2f}) | {cells} |")
        fish_frames += n_gt
        for k in names:
            total[k][0] += scores[k][0] / len(res)
            total[k][1] += scores[k][1]
    cells = " | ".join(
        f"{total[k][0]:.3f} / {total[k][1]} ({1000 * total[k][1] / fish_frames:.1f} per 1000)"
        for k in names
    )
    print(f"| all (mean IDF1 / switches) | | | {cells} |")


if __name__ == "__main__":
    main()

"""How many ID switches per 1000 fish-frames the synthetic top views leave to motion alone.

The 2D analogue of ``zef_oracle.py``, for issue 4's target on the synthetic 10-fish top
views (<= 1 switch per 1000 fish-frames). Two fish count as *apart* in a frame where their
true 2D centres are at least ``--near`` px apart: the oracle tracks them exactly there
(generous: a real tracker also loses fish in partial overlaps). A stretch of frames where
they are closer, one above the other in the image, is decided from the truth's own 2D
state at its two ends (position, velocity fitted over +-``--vel-frames``) under white-noise
acceleration, as in ``zef_oracle.py``: the likelier of "they continue" and "they exchange".
A wrong decision exchanges the two identities from the end of the stretch on; the oracle's
tracks, on the truth points, are scored with ``zf3d.evaluate`` at 8 px as
``trackers.py`` scores the tracker.

The fish also differ in length (``zf3d.synth``: 33 mm x U(0.9, 1.1)), a cue this oracle
does not use: it bounds what the motion decides.

Sets: synthetic top views as ``trackers.py`` makes them (640 x 512, mono, no boards),
``--videos`` videos from synthetic seed ``--seed``. Or ``--experiments`` (existing
synthetic experiment folders): with two views, the pair is apart where it is in either
view, the decisions are taken on the 3D truth (mm) and scored in 3D at ``--match-mm``,
issue 5's synthetic stereo target.

Usage::

    python benchmarks/switch_oracle.py [--fish 10] [--videos 6] [--frames 600] [--near 5 10]
    python benchmarks/switch_oracle.py --experiments DIR [DIR ...] --near 10 20
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from zef_oracle import oracle  # noqa: E402

MATCH_PX = 8.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fish", type=int, default=10)
    ap.add_argument("--videos", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed of the first video")
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--near", type=float, nargs="+", default=[5.0, 10.0], help="px")
    ap.add_argument("--vel-frames", type=int, default=3, help="velocity fitted over +- this")
    ap.add_argument("--experiments", nargs="+", type=Path, help="existing synthetic experiments")
    ap.add_argument("--match-mm", type=float, default=10.0, help="3D match threshold, mm")
    a = ap.parse_args()
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    from zf3d.evaluate import evaluate
    from zf3d.synth import make_experiment

    with tempfile.TemporaryDirectory() as tmp:
        if a.experiments:
            exps = a.experiments
        else:
            exps = [
                make_experiment(
                    Path(tmp) / f"s{k}",
                    fish=a.fish,
                    frames=a.frames,
                    mono=True,
                    seed=a.seed + k,
                    image_size=(640, 512),
                    n_boards=0,
                )
                for k in range(a.videos)
            ]
        sets = []
        for exp in exps:
            views = sorted((exp / "gt" / "tracks2d").glob("*.csv"))
            xy = [pd.read_csv(v).set_index(["id", "frame"])[["x", "y"]] for v in views]
            if len(views) > 1:
                gt = pd.read_csv(exp / "gt" / "tracks3d.csv")[["frame", "id", "x", "y", "z"]]
            else:
                gt = xy[0].reset_index()[["frame", "id", "x", "y"]]
            sets.append((gt, xy))
        stereo = len(sets[0][1]) > 1
        cols = ("x", "y", "z") if stereo else ("x", "y")
        threshold = a.match_mm if stereo else MATCH_PX
        what = (
            f"{len(exps)} synthetic stereo experiment(s), 3D decisions, scored at {threshold:g} mm"
            if stereo
            else f"synthetic top views, {a.fish} fish, {a.frames} frames, {a.videos} videos "
            f"from seed {a.seed}, scored at {threshold:g} px"
        )
        print(f"{what}; velocity over +-{a.vel_frames} frames; per 1000 fish-frames\n")
        print(
            "| apart at (px) | stretches | frames (median, max) | margin < 1 nat | wrong "
            "| oracle switches | oracle IDF1 (min) |"
        )
        print("|---|---|---|---|---|---|---|")
        for near in a.near:
            n_ev = n_wrong = n_tie = n_sw = 0
            lengths, idf1s = [], []
            fish_frames = 0
            for k, (gt, xy) in enumerate(sets):

                def apart(fr, i, j, xy=xy, near=near):
                    out = np.zeros(len(fr), bool)
                    for t in xy:  # apart in any view
                        d = t.loc[i].reindex(fr).to_numpy() - t.loc[j].reindex(fr).to_numpy()
                        out |= np.linalg.norm(d, axis=1) >= near
                    return out

                events, res = oracle(gt, apart, a.vel_frames, 1, columns=cols)
                m = evaluate(res, gt, threshold)
                n_ev += len(events)
                n_wrong += sum(not e["right"] for e in events)
                n_tie += sum(e["margin"] < 1 for e in events)
                n_sw += m["num_switches"]
                idf1s.append(m["idf1"])
                fish_frames += len(gt)
                lengths += [e["frames"] for e in events]
                for e in events:
                    if not e["right"]:
                        print(
                            f"  set {k}, apart at {near:g} px: fish {e['i']}-{e['j']} frames "
                            f"{e['frame']}-{e['end']}, margin {e['margin']:.1f}",
                            file=sys.stderr,
                        )
            per = 1000.0 / fish_frames
            print(
                f"| {near:g} | {n_ev * per:.1f} | "
                f"{np.median(lengths) if lengths else 0:.0f}, {max(lengths) if lengths else 0} | "
                f"{n_tie * per:.2f} | {n_wrong * per:.2f} | {n_sw * per:.2f} | "
                f"{np.mean(idf1s):.3f} ({np.min(idf1s):.3f}) |",
                flush=True,
            )


if __name__ == "__main__":
    main()

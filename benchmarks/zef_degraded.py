"""3D-ZeF from clean and degraded detections: the 3D stages against the benchmark's truth.

For each sequence in ../shared/data/3dzef, the head points of ``gt.txt`` become unlabelled
detections (``zf3d import-3dzef``), optionally degraded the way real detectors fail:

- Gaussian noise of ``--noise`` px on every detection;
- ``--drop`` of the detections removed at random;
- overlapping fish (the benchmark's occlusion flag) merged: in each view and frame, the
  occluded detections closer than ``--merge-px`` to each other become one detection at their
  mean (one detection standing for several fish).

Then ``zf3d.fuse3d.fuse`` (default parameters) and py-motmetrics at 5 mm, the benchmark's
0.5 cm protocol. Prints a table; every random draw comes from ``--seed``.

Usage::

    python benchmarks/zef_degraded.py [--noise 2] [--drop 0.1] [--merge-px 60] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data" / "3dzef"


def degrade(det: pd.DataFrame, rng, noise: float, drop: float, merge_px: float) -> pd.DataFrame:
    """Noisy, thinned, merged copy of one view's detections (see the module docstring)."""
    det = det.copy()
    det[["x", "y"]] += rng.normal(0.0, noise, (len(det), 2)) if noise > 0 else 0.0
    if merge_px > 0:
        rows = []
        for _, g in det.groupby("frame", sort=True):
            occ = g[g["occluded"] > 0]
            rest = g[g["occluded"] <= 0]
            taken = np.zeros(len(occ), bool)
            xy = occ[["x", "y"]].to_numpy()
            for i in range(len(occ)):
                if taken[i]:
                    continue
                near = ~taken & (np.linalg.norm(xy - xy[i], axis=1) < merge_px)
                taken |= near
                row = occ.iloc[i].copy()
                row[["x", "y"]] = xy[near].mean(axis=0)
                rows.append(row)
            rows.extend(r for _, r in rest.iterrows())
        det = pd.DataFrame(rows).sort_values("frame", kind="stable").reset_index(drop=True)
    if drop > 0:
        det = det[rng.random(len(det)) >= drop].reset_index(drop=True)
    return det


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=2.0, help="px")
    ap.add_argument("--drop", type=float, default=0.1, help="fraction of detections removed")
    ap.add_argument(
        "--merge-px", type=float, default=60.0, help="merge occluded detections closer than this"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default="{}", help="fuse3d parameters, JSON")
    ap.add_argument("--sequences", nargs="*", help="only these (e.g. 02)")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    logging.disable(logging.INFO)
    from zf3d.evaluate import evaluate
    from zf3d.fuse3d import fuse
    from zf3d.io.calibration import read_calibration
    from zf3d.io.zef import import_sequence
    from zf3d.track2d import unlinked_detections

    if not DATA.is_dir():
        raise SystemExit(f"{DATA} is absent")
    lines = [
        f"3D-ZeF, 5 mm threshold, {time.strftime('%Y-%m-%d')}; degraded = noise {a.noise} px, "
        f"{100 * a.drop:.0f} % dropped, occluded detections within {a.merge_px} px merged, seed {a.seed}, "
        f"fuse3d {a.params}",
        "",
        "| sequence | detections | MOTA | IDF1 | ID switches | MOTP (mm) | MT | ML | s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        seqs = sorted(p for p in DATA.iterdir() if (p / "gt.txt").is_file())
        for seq in [p for p in seqs if not a.sequences or p.name in a.sequences]:
            exp = import_sequence(seq, Path(tmp) / seq.name)
            group = read_calibration(exp / "calibration.yaml")
            gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
            n_fish = int(gt["id"].nunique())
            for label in ("clean", "degraded"):
                rng = np.random.default_rng(a.seed)
                tracks = {}
                for v in group.names:
                    det = pd.read_csv(exp / "detections" / f"{v}.csv")
                    if label == "degraded":
                        det = degrade(det, rng, a.noise, a.drop, a.merge_px)
                    tracks[v] = unlinked_detections(det)
                t0 = time.perf_counter()
                res = fuse(group, tracks, n_fish, 60.0, json.loads(a.params))
                dt = time.perf_counter() - t0
                m = evaluate(res, gt, 5.0)
                lines.append(
                    f"| {seq.name} | {label} | {m['mota']:.3f} | {m['idf1']:.3f} | {m['num_switches']} "
                    f"| {m['motp']:.2f} | {m['mostly_tracked']} | {m['mostly_lost']} | {dt:.0f} |"
                )
                print(lines[-1], file=sys.stderr, flush=True)
    print("\n".join(lines))


if __name__ == "__main__":
    main()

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
        [--seeds 0-9] [--breakdown]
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


def degrade(
    det: pd.DataFrame, rng, noise: float, drop: float, merge_px: float, return_merged=False
):
    """Noisy, thinned, merged copy of one view's detections (see the module docstring).

    With ``return_merged`` also a boolean Series on ``det``'s index: the detection was
    merged with another (before the drop). If ``det`` has a ``fish`` column (the truth fish
    of each detection), the result has ``members``: the tuple of fish each detection stands
    for. Neither changes the random draws.
    """
    det = det.copy()
    merged = pd.Series(False, index=det.index)
    if "fish" in det.columns:
        det["members"] = [(int(f),) for f in det["fish"]]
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
                if near.sum() > 1:
                    merged[occ.index[near]] = True
                row = occ.iloc[i].copy()
                row[["x", "y"]] = xy[near].mean(axis=0)
                if "fish" in occ.columns:
                    row["members"] = tuple(int(f) for f in occ["fish"].to_numpy()[near])
                rows.append(row)
            rows.extend(r for _, r in rest.iterrows())
        det = pd.DataFrame(rows).sort_values("frame", kind="stable").reset_index(drop=True)
    if drop > 0:
        det = det[rng.random(len(det)) >= drop].reset_index(drop=True)
    return (det, merged) if return_merged else det


def _fish_of_detections(det: pd.DataFrame, gt2d: pd.DataFrame) -> np.ndarray:
    """The truth fish of each (undegraded) detection: the same head point in its frame."""
    from scipy.optimize import linear_sum_assignment

    out = np.full(len(det), -1)
    at = {f: g for f, g in gt2d.groupby("frame")}
    for f, d in det.reset_index(drop=True).groupby("frame"):
        g = at.get(f)
        if g is None:
            continue
        dist = np.linalg.norm(
            d[["x", "y"]].to_numpy()[:, None] - g[["x", "y"]].to_numpy()[None], axis=-1
        )
        r, c = linear_sum_assignment(dist)
        out[d.index.to_numpy()[r]] = g["id"].to_numpy()[c]
    return out


def miss_breakdown(res: pd.DataFrame, gt: pd.DataFrame, merged: dict, threshold: float) -> list:
    """Where the 3D errors are: truth fish-frames by the views in which the fish was merged.

    Each frame's truth points are matched to the output points by a Hungarian assignment on
    the 3D distance (no identities); a truth point with no match within ``threshold`` (mm)
    is a miss. ``merged``: view -> set of (frame, fish) merged in that view.

    Returns
    -------
    list of tuple
        ``(category, fish-frames, misses, median error mm, 90th percentile mm)``.
    """
    from scipy.optimize import linear_sum_assignment

    err = np.full(len(gt), np.inf)
    at = {f: g for f, g in res.groupby("frame")}
    gt = gt.reset_index(drop=True)
    for f, g in gt.groupby("frame"):
        o = at.get(f)
        if o is None:
            continue
        dist = np.linalg.norm(
            g[["x", "y", "z"]].to_numpy()[:, None] - o[["x", "y", "z"]].to_numpy()[None], axis=-1
        )
        r, c = linear_sum_assignment(dist)
        err[g.index.to_numpy()[r]] = dist[r, c]
    keys = list(zip(gt["frame"], gt["id"], strict=True))
    views = sorted(merged)
    flags = np.array([[k in merged[v] for v in views] for k in keys]).reshape(len(gt), len(views))
    cats = {"in no view": ~flags.any(axis=1)}
    for j, v in enumerate(views):
        cats[f"{v} only"] = flags[:, j] & (flags.sum(axis=1) == 1)
    cats["every view"] = flags.all(axis=1)
    out = []
    for name, sel in cats.items():
        e = err[sel]
        fin = e[np.isfinite(e)]
        out.append(
            (
                name,
                int(sel.sum()),
                int((e > threshold).sum()),
                float(np.median(fin)) if fin.size else float("nan"),
                float(np.percentile(fin, 90)) if fin.size else float("nan"),
            )
        )
    return out


def _parse_seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,5`` as a list of ints (ValueError otherwise)."""
    if "-" in text:
        lo, hi = (int(x) for x in text.split("-"))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise", type=float, default=2.0, help="px")
    ap.add_argument("--drop", type=float, default=0.1, help="fraction of detections removed")
    ap.add_argument(
        "--merge-px", type=float, default=60.0, help="merge occluded detections closer than this"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--seeds",
        help="several degradation seeds, e.g. 0-9 or 0,3,5 (overrides --seed): a row per "
        "seed and the means; a single run's IDF1 moves by 0.1-0.2 with single decisions",
    )
    ap.add_argument("--params", default="{}", help="fuse3d parameters, JSON")
    ap.add_argument("--sequences", nargs="*", help="only these (e.g. 02)")
    ap.add_argument(
        "--breakdown",
        action="store_true",
        help="also tabulate the degraded runs' misses by the views in which the fish was merged",
    )
    a = ap.parse_args()
    try:
        seeds = _parse_seeds(a.seeds) if a.seeds else [a.seed]
    except ValueError:
        raise SystemExit(f"--seeds {a.seeds!r}: use a range (0-9) or a list (0,3,5)") from None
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
        f"{100 * a.drop:.0f} % dropped, occluded detections within {a.merge_px} px merged, seeds {a.seeds or a.seed}, "
        f"fuse3d {a.params}",
        "",
        "| sequence | detections | MOTA | IDF1 | ID switches | MOTP (mm) | MT | ML | s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    extra: list[str] = []
    scores: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        seqs = sorted(p for p in DATA.iterdir() if (p / "gt.txt").is_file())
        for seq in [p for p in seqs if not a.sequences or p.name in a.sequences]:
            exp = import_sequence(seq, Path(tmp) / seq.name)
            group = read_calibration(exp / "calibration.yaml")
            gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
            n_fish = int(gt["id"].nunique())
            for label, seed in [("clean", seeds[0])] + [("degraded", s) for s in seeds]:
                rng = np.random.default_rng(seed)
                tracks, merged = {}, {}
                for v in group.names:
                    det = pd.read_csv(exp / "detections" / f"{v}.csv")
                    if label == "degraded":
                        det0 = det
                        det, m = degrade(det, rng, a.noise, a.drop, a.merge_px, True)
                        if a.breakdown:
                            gt2d = pd.read_csv(exp / "gt" / "tracks2d" / f"{v}.csv")
                            fish = _fish_of_detections(det0, gt2d)
                            fr = det0["frame"].to_numpy()
                            merged[v] = {(int(fr[i]), int(fish[i])) for i in np.flatnonzero(m)}
                    tracks[v] = unlinked_detections(det)
                t0 = time.perf_counter()
                res = fuse(group, tracks, n_fish, 60.0, json.loads(a.params))
                dt = time.perf_counter() - t0
                m = evaluate(res, gt, 5.0)
                if label == "degraded":
                    scores.setdefault(seq.name, []).append(
                        (m["mota"], m["idf1"], m["num_switches"])
                    )
                    if len(seeds) > 1:
                        label = f"degraded, seed {seed}"
                lines.append(
                    f"| {seq.name} | {label} | {m['mota']:.3f} | {m['idf1']:.3f} | {m['num_switches']} "
                    f"| {m['motp']:.2f} | {m['mostly_tracked']} | {m['mostly_lost']} | {dt:.0f} |"
                )
                print(lines[-1], file=sys.stderr, flush=True)
                if merged:
                    for cat, n, miss, med, p90 in miss_breakdown(res, gt, merged, 5.0):
                        name = f"{seq.name}, seed {seed}" if len(seeds) > 1 else seq.name
                        extra.append(f"| {name} | {cat} | {n} | {miss} | {med:.2f} | {p90:.2f} |")
    if len(seeds) > 1:
        lines += [
            "",
            "| sequence | degraded runs | MOTA (mean) | IDF1 (mean) | ID switches (mean) "
            "| runs with MOTA and IDF1 >= 0.95 |",
            "|---|---|---|---|---|---|",
        ]
        for name, sc in scores.items():
            x = np.array(sc)
            both = int(((x[:, 0] >= 0.95) & (x[:, 1] >= 0.95)).sum())
            lines.append(
                f"| {name} | {len(x)} | {x[:, 0].mean():.3f} | {x[:, 1].mean():.3f} "
                f"| {x[:, 2].mean():.1f} | {both} |"
            )
    if extra:
        lines += [
            "",
            "Where the degraded runs' misses are: truth fish-frames by the views in which "
            "the fish's detection was merged with another (before the drop); a miss is a "
            "truth point with no output point within 5 mm (per-frame Hungarian matching on "
            "the 3D distance, identities aside).",
            "",
            "| sequence | merged in | fish-frames | misses | median error (mm) | 90 % (mm) |",
            "|---|---|---|---|---|---|",
            *extra,
        ]
    print("\n".join(lines))


if __name__ == "__main__":
    main()

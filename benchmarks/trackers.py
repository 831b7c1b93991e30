"""zf3d's 2D tracker against two baselines on the same detections; prints a Markdown table.

Trackers:

- ``zf3d (hybrid)``: :func:`zf3d.track2d.track_source` with the default parameters;
- ``uniform motion``: the same filter with ``motion_model: uniform`` (constant velocity, no
  third-order step model and no attenuated turning; the paper's Fig. 5 comparison);
- ``zf3d, online only``: the same without the offline stitching (:mod:`zf3d.stitch`), i.e.
  the paper's online joint filter alone; ``zf3d + split_blobs``: with
  :func:`zf3d.detect.split_blobs`;
- ``Hungarian NN``: :func:`zf3d.baselines.hungarian_nn` on the blobs of
  :func:`zf3d.baselines.detect_source` (same background, threshold and blobs as track2d).

On the synthetic sets, also external point detections (the true 2D positions with 1 px
noise, 5 % dropped): :func:`zf3d.track2d.track_detections` against Hungarian NN.

Sets: synthetic top views (640 x 512, :func:`zf3d.synth.make_experiment`, mono, no boards)
with 5 and 10 fish, ``--videos`` videos each (synthetic seeds ``--seed`` onwards: one video
is one shoal, and which tracker wins can change from one to the next), and the real
FastTrack set ``../shared/data/fasttrack`` (14 fish,
200 frames) when present. Metrics from :func:`zf3d.evaluate.evaluate`: MOTA, IDF1, ID
switches (2D match threshold 8 px synthetic, 5 px FastTrack), and frames/s (detection
included, background sampling included, one process, wall clock).

Usage::

    python benchmarks/trackers.py [--frames 600] [--seed 0] [--videos 2] [--nn-gate 30]
                                  [--out FILE]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
# FastTrack: a reference row this close to where a fish the reference drops is expected is
# the other fish of their crossing (half a body length, px)
CROSSING_RADIUS_PX = 20.0


def _runs(src_path: Path, n: int, nn_gate: float):
    from zf3d.baselines import detect_source, hungarian_nn
    from zf3d.io.video import FrameSource
    from zf3d.track2d import track_source

    def pf(**params):
        return lambda seed: track_source(FrameSource(src_path), n, {**params, "seed": seed})

    def nn(seed):
        return hungarian_nn(detect_source(FrameSource(src_path), {}), n, nn_gate)

    return [
        ("zf3d (hybrid)", pf(), True),
        ("zf3d, online only (no stitching)", pf(stitch={"enabled": False}), True),
        ("zf3d + split_blobs", pf(split_blobs=True), True),
        ("uniform motion", pf(motion_model="uniform"), True),
        ("Hungarian NN", nn, False),
    ]


def _detection_runs(gt: pd.DataFrame, n: int, nn_gate: float, seed: int):
    """Trackers on external point detections: the truth with 1 px noise and 5 % dropped."""
    import numpy as np

    from zf3d.baselines import hungarian_nn
    from zf3d.track2d import track_detections

    rng = np.random.default_rng(seed)
    det = gt.copy()
    det[["x", "y"]] += rng.normal(0.0, 1.0, (len(det), 2))
    det = det[rng.random(len(det)) > 0.05][["frame", "x", "y"]].reset_index(drop=True)
    blobs = [
        g.assign(label=np.arange(1, len(g) + 1), area=1, major=0.0, minor=0.0, angle=0.0)
        for _, g in det.groupby("frame")
    ]
    return [
        (
            "zf3d on points (detection_size_px 12)",
            lambda s: track_detections(det, n, {"seed": s}),
            True,
        ),
        ("Hungarian NN on points", lambda s: hungarian_nn(blobs, n, nn_gate), False),
    ]


def _score(name, videos, threshold, frames, n_frames, seeds, scorings=(("", None, None),)):
    """Score every tracker on every video; the random ones once per tracker seed 0..seeds-1.

    ``videos``: (runs, truth) per video, the runs of each in the same tracker order; a
    tracker's row pools all its runs (videos x seeds). ``scorings``: (set-name suffix,
    ``n_objects`` of :func:`zf3d.evaluate.evaluate`, radius of
    :func:`zf3d.evaluate.crossing_partners` or None) triples; each gives its own rows from
    the same runs.
    """
    from zf3d.evaluate import crossing_partners, evaluate

    rows = []
    for t, (tracker, _, random) in enumerate(videos[0][0]):
        ms = {suffix: [] for suffix, _, _ in scorings}
        fps, ids = [], []
        for v, (runs, gt) in enumerate(videos):
            fn = runs[t][1]
            for seed in range(seeds if random else 1):
                t0 = time.perf_counter()
                df = fn(seed)
                dt = time.perf_counter() - t0
                for suffix, n_obj, radius in scorings:
                    truth = gt if radius is None else gt[~crossing_partners(gt, radius)]
                    ms[suffix].append(
                        evaluate(df[["frame", "id", "x", "y"]], truth, threshold, frames, n_obj)
                    )
                fps.append(n_frames / dt)
                ids.append(int(df["id"].nunique()))
                print(
                    f"  {name} / {tracker} / video {v} / seed {seed}: done in {dt:.1f} s",
                    file=sys.stderr,
                )
        for suffix, _, _ in scorings:
            rows.append((name + suffix, tracker, ms[suffix], sum(fps) / len(fps), max(ids)))
    return rows


def _cell(ms, key, fmt):
    v = [m[key] for m in ms]
    mean = sum(v) / len(v)
    if len(v) == 1:
        return format(mean, fmt)
    return f"{format(mean, fmt)} ({format(min(v), fmt)}-{format(max(v), fmt)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600, help="frames per synthetic video")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first synthetic video")
    ap.add_argument(
        "--videos", type=int, default=2, help="synthetic videos per fish count (seeds --seed..)"
    )
    ap.add_argument(
        "--nn-gate", type=float, default=30.0, help="Hungarian NN linking gate, px (default 30)"
    )
    ap.add_argument(
        "--tracker-seeds",
        type=int,
        default=3,
        help="runs of each random tracker, seeds 0..N-1 (identities vary with the seed)",
    )
    ap.add_argument("--skip-synth", action="store_true")
    ap.add_argument("--out", help="also write the table (Markdown) to this file")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    logging.disable(logging.INFO)
    from zf3d.synth import make_experiment

    rows = []
    notes = []
    with tempfile.TemporaryDirectory() as tmp:
        if not a.skip_synth:
            for n in (5, 10):
                vids, pts = [], []
                for k in range(a.videos):
                    exp = make_experiment(
                        Path(tmp) / f"s{n}_{k}",
                        fish=n,
                        frames=a.frames,
                        mono=True,
                        seed=a.seed + k,
                        image_size=(640, 512),
                        n_boards=0,
                    )
                    gt = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv")
                    vids.append((_runs(exp / "videos" / "top.mp4", n, a.nn_gate), gt))
                    pts.append((_detection_runs(gt, n, a.nn_gate, a.seed + k), gt))
                label = f", {a.videos} videos" if a.videos > 1 else ""
                name = f"synthetic {n} fish, {a.frames} frames{label}"
                rows += _score(name, vids, 8.0, "all", a.frames, a.tracker_seeds)
                rows += _score(
                    f"synthetic {n} fish, point detections{label}",
                    pts,
                    8.0,
                    "all",
                    a.frames,
                    a.tracker_seeds,
                )
    ft = DATA / "fasttrack"
    if (ft / "tracking.txt").is_file():
        from zf3d.evaluate import crossing_partners

        ref = pd.read_csv(ft / "tracking.txt", sep="\t")
        gt = ref.rename(columns={"xBody": "x", "yBody": "y", "imageNumber": "frame"})[
            ["frame", "id", "x", "y"]
        ]
        n_img = len(list((ft / "images").iterdir()))
        full = int((gt.groupby("frame").size() == 14).sum())
        notes.append(
            f"FastTrack reference: {len(gt)} points of {14 * n_img} fish-frames "
            f"({n_img - gt['frame'].nunique()} frames absent, {full} frames with all 14 fish); "
            "scored with frames='gt': frames absent from the reference are not scored. The "
            "reference leaves out fish during crossings, so in a scored frame with k < 14 "
            "reference points: **gaps ignored** (n_objects=14, as MOTChallenge ignore "
            "regions): up to 14 - k tracker points with no reference point within 5 px are "
            "not scored; **strict**: they count as false positives (MOTA) and unmatched "
            f"predictions (IDF1), which caps a perfect tracker's IDF1 at "
            f"{2 * len(gt) / (len(gt) + 14 * n_img):.3f}. **Crossing partners left out**: "
            "as gaps ignored, without the reference rows of the other fish of a crossing "
            "(kept at the merged blob's centre, at about twice its body area; "
            f"`zf3d.evaluate.crossing_partners`, {CROSSING_RADIUS_PX:g} px, half a body "
            f"length): {int(crossing_partners(gt, CROSSING_RADIUS_PX).sum())} rows."
        )
        rows += _score(
            f"FastTrack 14 fish, {n_img} frames",
            [(_runs(ft / "images", 14, a.nn_gate), gt)],
            5.0,
            "gt",
            n_img,
            a.tracker_seeds,
            scorings=(
                (", gaps ignored", 14, None),
                (", crossing partners left out", 14, CROSSING_RADIUS_PX),
                (", strict", None, None),
            ),
        )
    lines = [
        f"zf3d 2D trackers vs baselines, {time.strftime('%Y-%m-%d')}, "
        f"`python benchmarks/trackers.py --frames {a.frames} --seed {a.seed} "
        f"--videos {a.videos} --nn-gate {a.nn_gate:g} --tracker-seeds {a.tracker_seeds}`",
        "",
        f"Random trackers: mean (min-max) over tracker seeds 0..{a.tracker_seeds - 1}"
        f" (synthetic sets: and over their {a.videos} videos, seeds {a.seed}-"
        f"{a.seed + a.videos - 1}).",
        "",
        "| set | tracker | MOTA | IDF1 | ID switches | FP | FN | ids | frames/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, tracker, ms, fps, ids in rows:
        lines.append(
            f"| {name} | {tracker} | {_cell(ms, 'mota', '.3f')} | {_cell(ms, 'idf1', '.3f')} | "
            f"{_cell(ms, 'num_switches', '.1f')} | {_cell(ms, 'num_false_positives', '.0f')} | "
            f"{_cell(ms, 'num_misses', '.0f')} | {ids} | {fps:.1f} |"
        )
    lines += ["", *notes]
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()

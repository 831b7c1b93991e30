"""Peak memory and identities of track2d on a long synthetic recording (issue 7).

Generates two synthetic 1280 x 1024 top views with the same fish and motion model, one
``--minutes`` long and one a tenth of that, tracks each in its own process (default
parameters), and prints a Markdown table: frames, decode-only and track2d frames/s and
their ratio (on a long video the background sample seeks, so track2d decodes each frame
once; on a short one it decodes the video twice), peak resident memory,
the long run's memory relative to the short one, and MOTA / IDF1 / ID switches against the
synthetic truth (8 px), and the long run minute by minute (each minute scored on its own,
with the share of fish-frames in merged blobs: switches follow the shoal's merges, and a
short benchmark video sees only its first minute). From the measured per-frame figures it
then estimates the memory of one hour of two-view 60 fps video through the workflow, where
each view's track2d is its own job.

Usage::

    python benchmarks/long_video.py [--minutes 10] [--fps 30] [--fish 5] [--out FILE]

A 10-minute 30 fps recording is 18000 frames: about 15 min to render and 10 min to track
on one core of the development machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

TRACK = """
import json, logging, resource, sys, time
from zf3d.io.video import FrameSource
from zf3d.track2d import track_source
logging.disable(logging.INFO)
src = FrameSource(sys.argv[1]); t0 = time.perf_counter()
df = track_source(src, int(sys.argv[2]), {})
dt = time.perf_counter() - t0
df.to_csv(sys.argv[3], index=False)
peak = max(resource.getrusage(w).ru_maxrss for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
print(json.dumps({"fps": src.n_frames / dt, "frames": src.n_frames, "peak_mb": peak / 1024,
                  "rows": len(df), "ids": int(df["id"].nunique())}))
"""


DECODE = """
import json, sys, time
from zf3d.io.video import FrameSource
src = FrameSource(sys.argv[1]); n = 0; t0 = time.perf_counter()
for frame in src:
    n += 1
print(json.dumps({"fps": n / (time.perf_counter() - t0)}))
"""


def _decode_fps(video: Path) -> float:
    """Decode-only frames/s of the video (to grey, as track2d reads it), in its own process."""
    r = subprocess.run(
        [sys.executable, "-c", DECODE, str(video)], capture_output=True, text=True, cwd=REPO
    )
    if r.returncode:
        raise SystemExit(f"decoding failed on {video}:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])["fps"]


def _track(video: Path, fish: int, out: Path) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", TRACK, str(video), str(fish), str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
        check=False,
    )
    if r.returncode:
        raise SystemExit(f"track2d failed on {video}:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def per_minute(tracks, gt, frames_per_minute: int) -> list[str]:
    """Markdown rows: per minute of the run, MOTA / IDF1 / switches and merged fish-frames."""
    from zf3d.evaluate import evaluate

    rows = []
    for k, t0 in enumerate(range(0, int(gt["frame"].max()) + 1, frames_per_minute)):
        t1 = t0 + frames_per_minute
        t = tracks[(tracks["frame"] >= t0) & (tracks["frame"] < t1)]
        g = gt[(gt["frame"] >= t0) & (gt["frame"] < t1)]
        ev = evaluate(t[["frame", "id", "x", "y"]], g, 8.0)
        merged = float((t["n_in_blob"] > 1).mean()) if len(t) else float("nan")
        rows.append(
            f"| {k + 1} | {ev['mota']:.3f} | {ev['idf1']:.3f} | {ev['num_switches']} | "
            f"{100 * merged:.0f} % |"
        )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the long video")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--fish", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="also write the table (Markdown) to this file")
    ap.add_argument("--keep", help="keep the videos and tracks in this folder")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    logging.disable(logging.INFO)
    import pandas as pd

    from zf3d.evaluate import evaluate
    from zf3d.synth import make_experiment

    n_long = int(round(a.minutes * 60 * a.fps))
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = a.keep or scratch
        for n in (n_long // 10, n_long):
            t0 = time.perf_counter()
            exp = make_experiment(
                Path(tmp) / f"v{n}",
                fish=a.fish,
                frames=n,
                mono=True,
                seed=a.seed,
                image_size=(1280, 1024),
                fps=a.fps,
                n_boards=0,
            )
            t_synth = time.perf_counter() - t0
            out = Path(tmp) / f"tracks{n}.csv"
            m = _track(exp / "videos" / "top.mp4", a.fish, out)
            m["decode_fps"] = _decode_fps(exp / "videos" / "top.mp4")
            gt = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv")
            ev = evaluate(pd.read_csv(out)[["frame", "id", "x", "y"]], gt, 8.0)
            rows.append((n, t_synth, m, ev))
            if n == n_long:
                minutes = per_minute(pd.read_csv(out), gt, int(round(60 * a.fps)))
            print(f"  {n} frames: rendered in {t_synth:.0f} s, tracked: {m}", file=sys.stderr)
    (n0, _, m0, _), (n1, _, m1, _) = rows
    per_frame_mb = max(m1["peak_mb"] - m0["peak_mb"], 0.0) / max(n1 - n0, 1)
    hour = 3600 * 60  # frames of one hour at 60 fps
    est = m1["peak_mb"] + per_frame_mb * (hour - n1)
    lines = [
        f"Long synthetic recording, {a.fish} fish, 1280 x 1024, {a.fps:g} fps, "
        f"{time.strftime('%Y-%m-%d')}: `python benchmarks/long_video.py --minutes "
        f"{a.minutes:g} --fps {a.fps:g} --fish {a.fish}`",
        "",
        "| frames | minutes | decode frames/s | track2d frames/s | ratio | peak MB | "
        "peak / short run | MOTA | IDF1 | ID switches | ids |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, _, m, ev in rows:
        lines.append(
            f"| {n} | {n / a.fps / 60:.1f} | {m['decode_fps']:.0f} | {m['fps']:.1f} | "
            f"{m['fps'] / m['decode_fps']:.2f} | {m['peak_mb']:.0f} | "
            f"{m['peak_mb'] / m0['peak_mb']:.3f} | {ev['mota']:.3f} | {ev['idf1']:.3f} | "
            f"{ev['num_switches']} | {m['ids']} |"
        )
    lines += [
        "",
        "The long run minute by minute (each minute scored on its own):",
        "",
        "| minute | MOTA | IDF1 | ID switches | fish-frames merged |",
        "|---|---|---|---|---|",
        *minutes,
        "",
        f"Memory growth: {per_frame_mb * 1024:.2f} kB per frame ({a.fish} fish). One hour of "
        f"60 fps video ({hour} frames) per view: about {est:.0f} MB for its track2d job; the "
        "workflow runs one track2d job per view (two views in parallel: about "
        f"{2 * est:.0f} MB), then fuse3d on the 2D tables.",
    ]
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()

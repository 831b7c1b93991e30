"""What the particle count buys: track2d's throughput ratio against its identities.

Issue 7's ratio targets (track2d >= 0.5 x the decode-only rate for <= 10 fish) are out of
reach on two cores with 500 particles (``benchmarks/cpu_floor.py``); fewer particles cost
identities (issue 4). This prints the trade-off, in one run, on the same videos: per
particle count, track2d frames/s, its ratio to the decode-only rate of the same video
(measured in the same run), and the identities against the truth (MOTA, IDF1, ID switches,
:func:`zf3d.evaluate.evaluate`), each tracker seed a run.

Videos: synthetic 1280 x 1024 top views (:func:`zf3d.synth.make_experiment`, mono, no
boards) with 5 and 10 fish, the sizes of ``benchmarks/throughput.py``.

Usage::

    python benchmarks/particles.py [--frames 900] [--particles 500 250 125] [--seeds 3]
                                   [--threshold 16] [--out FILE]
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


def _decode_fps(path: Path) -> float:
    from zf3d.io.video import FrameSource

    src = FrameSource(path)
    t0 = time.perf_counter()
    n = sum(1 for _ in src)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=900, help="frames per synthetic video")
    ap.add_argument("--particles", type=int, nargs="+", default=[500, 250, 125])
    ap.add_argument("--seeds", type=int, default=3, help="tracker seeds 0 .. N-1 per setting")
    ap.add_argument("--threshold", type=float, default=16.0, help="match distance, px")
    ap.add_argument("--out", help="also write the table (Markdown) to this file")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    logging.disable(logging.INFO)
    from zf3d.evaluate import evaluate
    from zf3d.io.video import FrameSource
    from zf3d.synth import make_experiment
    from zf3d.track2d import track_source

    lines = [
        f"track2d against its particle count, {a.frames} frames, 1280 x 1024, "
        f"{a.seeds} tracker seed(s), {a.threshold:g} px, {time.strftime('%Y-%m-%d')}",
        "",
        "| fish | particles | decode fps | track2d fps | ratio | MOTA | IDF1 (min-max) | ID switches |",
        "|---|---|---|---|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for n in (5, 10):
            exp = make_experiment(
                Path(tmp) / f"s{n}",
                fish=n,
                frames=a.frames,
                mono=True,
                seed=n,
                image_size=(1280, 1024),
                n_boards=0,
            )
            video = exp / "videos" / "top.mp4"
            gt = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv")
            # compiled kernels loaded and the file cached before anything is timed
            track_source(FrameSource(video).window(0, 50), n, {})
            decode = _decode_fps(video)
            for particles in a.particles:
                fps, ms = [], []
                for seed in range(a.seeds):
                    t0 = time.perf_counter()
                    df = track_source(FrameSource(video), n, {"particles": particles, "seed": seed})
                    fps.append(a.frames / (time.perf_counter() - t0))
                    ms.append(evaluate(df[["frame", "id", "x", "y"]], gt, a.threshold))
                    print(f"  {n} fish, {particles} particles, seed {seed}", file=sys.stderr)
                idf1 = [m["idf1"] for m in ms]
                mean = sum(fps) / len(fps)
                lines.append(
                    f"| {n} | {particles} | {decode:.0f} | {mean:.1f} | {mean / decode:.2f} | "
                    f"{sum(m['mota'] for m in ms) / len(ms):.3f} | "
                    f"{sum(idf1) / len(idf1):.3f} ({min(idf1):.3f}-{max(idf1):.3f}) | "
                    f"{sum(m['num_switches'] for m in ms) / len(ms):.1f} |"
                )
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()

"""Throughput of zf3d's 2D tracker against the decoding floor, on the same videos, in one run.

Prints a table: decode-only frames/s (OpenCV, straight to grey as ``FrameSource`` reads:
the luma plane where the format allows, :func:`zf3d.io.video._luma_range`; also via BGR,
the floor of the tables before 2026-12-14), track2d frames/s (background sampling
included), their ratio (to the first floor), the ratio with two chunks tracked in two processes
(``chunk_frames`` = half the video, ``workers: 2``), and the peak resident memory of each measurement (each
runs in its own process so the peaks do not mix). Also the GTSAM smoothing time per 1000
frames per fish, the smoother-noise fit's, and the wall time of the whole workflow on
`make demo`'s example.

Usage::

    python benchmarks/throughput.py [--frames 300] [--skip-synth] [--skip-demo] [--out FILE]

Videos: synthetic 1280 x 1024 top views with 5 and 10 fish (generated into a temporary
folder), and, when ../shared/data is present, fish100/sampleVideo.mp4 (~100 fish) and
idtracker/test_A.avi (8 fish).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

DECODE = """
import json, resource, sys, time
import zf3d.io.video as video
from zf3d.io.video import FrameSource
if sys.argv[2] == "bgr":  # the earlier floor: every frame to BGR, then to grey
    video._luma_range = lambda *a: None
src = FrameSource(sys.argv[1]); n = 0; t0 = time.perf_counter()
for frame in src:
    n += 1
dt = time.perf_counter() - t0
print(json.dumps({"fps": n / dt, "frames": n, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

TRACK = """
import json, logging, resource, sys, time
from zf3d.io.video import FrameSource
from zf3d.track2d import track_source
logging.disable(logging.INFO)
src = FrameSource(sys.argv[1]); t0 = time.perf_counter()
df = track_source(src, int(sys.argv[2]), json.loads(sys.argv[3]))
dt = time.perf_counter() - t0
peak = max(resource.getrusage(w).ru_maxrss for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
print(json.dumps({"fps": src.n_frames / dt, "frames": src.n_frames, "ids": int(df["id"].nunique()),
                  "peak_mb": peak / 1024}))
"""

SMOOTH = """
import json, time
import numpy as np
from zf3d.kalman import fit_noise
from zf3d.smooth import smooth_track
rng = np.random.default_rng(0); n = 1000
t = np.arange(n) / 30.0
truth = np.column_stack([60 * np.sin(t), 40 * np.cos(0.7 * t), 550 + 10 * t])
meas = truth + rng.normal(0, 1.0, truth.shape)
cov = np.tile(np.eye(3), (n, 1, 1))
t0 = time.perf_counter(); smooth_track(meas, 30.0); dt = time.perf_counter() - t0
t0 = time.perf_counter(); fit_noise([meas] * 10, [cov] * 10, 30.0); fit = time.perf_counter() - t0
print(json.dumps({"s_per_1000_frames_per_fish": dt, "fit_s_per_1000_frames_per_fish": fit / 10}))
"""


def _run(code: str, *args: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _demo_workflow(root: Path) -> float:
    """Wall time (s) of the whole workflow on `make demo`'s example, generated into ``root``
    (not timed) and run with ``snakemake --cores 2`` into ``root / "results"``."""
    from zf3d.synth import make_experiment

    exp = make_experiment(root / "demo", fish=5, frames=600, seed=1)
    # the rules call the zf3d console script of this interpreter's environment
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
           "--cores", "2", "--directory", str(root), "--quiet",
           "--config", f"experiments={exp}", f"results={root / 'results'}"]  # fmt: skip
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per synthetic video")
    ap.add_argument("--skip-synth", action="store_true")
    ap.add_argument("--skip-demo", action="store_true", help="do not time the demo workflow")
    ap.add_argument("--out", help="also write the table (Markdown) to this file")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    from zf3d.synth import make_experiment

    videos = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if not a.skip_synth:
            for n in (5, 10):
                exp = make_experiment(
                    tmp / f"s{n}",
                    fish=n,
                    frames=a.frames,
                    mono=True,
                    seed=n,
                    image_size=(1280, 1024),
                    n_boards=0,
                )
                videos.append((f"synthetic {n} fish 1280x1024", exp / "videos" / "top.mp4", n))
        for name, rel, n in [
            ("fish100 sampleVideo 1024x1024", "fish100/sampleVideo.mp4", 100),
            ("idtracker test_A 1160x938", "idtracker/test_A.avi", 8),
        ]:
            if (DATA / rel).is_file():
                videos.append((name, DATA / rel, n))
        rows = []
        for name, path, n in videos:
            dec = _run(DECODE, path, "grey")
            bgr = _run(DECODE, path, "bgr")
            trk = _run(TRACK, path, n, "{}")
            # two chunks in two processes (a chunk starting within SEEK_MIN_GAP frames of
            # the start decodes the frames before it; a later one seeks);
            # an overlap of a fifth of the video, so these short videos do split in two
            half = -(-dec["frames"] // 2)
            chunked = {"chunk_frames": half, "chunk_overlap": dec["frames"] // 5, "workers": 2}
            par = _run(TRACK, path, n, json.dumps(chunked))
            rows.append(
                (
                    name,
                    dec["frames"],
                    dec["fps"],
                    bgr["fps"],
                    trk["fps"],
                    trk["fps"] / dec["fps"],
                    par["fps"] / dec["fps"],
                    dec["peak_mb"],
                    trk["peak_mb"],
                    trk["ids"],
                    n,
                )
            )
        sm = _run(SMOOTH)
        demo = None if a.skip_demo else _demo_workflow(Path(tmp) / "demo")
    lines = [
        f"zf3d throughput, {time.strftime('%Y-%m-%d')}, {sys.platform}, python {sys.version.split()[0]}",
        "",
        "| video | frames | decode fps | decode fps, via BGR | track2d fps | ratio "
        "| ratio, 2 workers | decode peak MB | track2d peak MB | ids / fish |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r[0]} | {r[1]} | {r[2]:.0f} | {r[3]:.0f} | {r[4]:.1f} | {r[5]:.2f} | {r[6]:.2f} "
            f"| {r[7]:.0f} | {r[8]:.0f} | {r[9]} / {r[10]} |"
        )
    lines += [
        "",
        f"GTSAM smoothing: {sm['s_per_1000_frames_per_fish']:.3f} s per 1000 frames per fish",
        f"Smoother noise fit (`zf3d.kalman.fit_noise`, 10 fish x 1000 frames): "
        f"{sm['fit_s_per_1000_frames_per_fish']:.3f} s per 1000 frames per fish",
    ]
    if demo is not None:
        lines.append(
            f"Demo workflow (`make demo`'s example, 5 fish, 2 views x 600 frames, "
            f"`snakemake --cores 2`): {demo:.0f} s wall time"
        )
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()

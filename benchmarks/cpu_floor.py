"""The CPU floor of track2d against the decoder: what bounds issue 7's throughput ratio.

Issue 7 asks for track2d >= 0.5 x the decode-only rate (<= 10 fish, 1280 x 1024) and
>= 0.25 x (the 100-fish video), on a 2-core machine. Per video, in one process, on its
first ``--frames`` frames, this measures per frame:

- **decode**: `FrameSource` (straight to grey), wall time and CPU time (FFmpeg's frame
  threads included: the decode-only rate already uses both cores);
- **detection**: contrast, mask and blobs (:func:`zf3d.detect.find_blobs`) on the decoded
  frames, CPU time (OpenCV's own threads included, as in track2d);
- **filter**: :class:`zf3d.track2d.ParticleTracker` over the precomputed blobs (stitching
  off), CPU time, and the share of it spent inside the compiled kernels of
  :mod:`zf3d.kernels` (cProfile, on a second identical run: the kernels are few long calls,
  so their times are exact; the rest is the filter's Python and numpy).

Even with none of the filter's Python and numpy time left and perfect overlap on two cores,
track2d needs ``max((decode CPU + detection + kernels) / 2, kernels)`` of wall time per
frame (the filter is one thread). ``decode wall / that`` bounds the ratio; the table also
gives the bound with today's whole filter in place of the kernels.

Usage::

    python benchmarks/cpu_floor.py [--frames 300]

Videos as in ``benchmarks/throughput.py``: synthetic 1280 x 1024 top views with 5 and 10
fish (generated into a temporary folder), and, when ../shared/data is present,
fish100/sampleVideo.mp4 and idtracker/test_A.avi.
"""

from __future__ import annotations

import argparse
import cProfile
import logging
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"


def measure(path: Path, n_fish: int, n_frames: int) -> dict:
    """Per-frame times (ms) of decoding, detection and the filter on one video."""
    from zf3d import track2d as t2
    from zf3d.detect import contrast, find_blobs, mask_from_contrast
    from zf3d.io.video import FrameSource

    p = t2.params_with_defaults({})
    p, background, single = t2._source_background(FrameSource(path), p, n_fish)
    bg = np.clip(np.rint(np.asarray(background, dtype=np.float32)), 0, 255).astype(np.uint8)
    pol = p["polarity"] if p["polarity"] != "auto" else "dark"

    frames = []
    w0, c0 = time.perf_counter(), time.process_time()
    for k, f in enumerate(FrameSource(path)):
        if k >= n_frames:
            break
        frames.append(f)
    n = len(frames)
    dec_wall = (time.perf_counter() - w0) / n
    dec_cpu = (time.process_time() - c0) / n

    def detect(f):
        return find_blobs(
            mask_from_contrast(contrast(f, bg, pol), p["threshold"]), p["min_area_px"]
        )

    # timed without keeping the results: fresh label images for every frame would add
    # page faults that track2d (one frame at a time) does not have
    c0 = time.process_time()
    for f in frames:
        detect(f)
    det_cpu = (time.process_time() - c0) / n
    obs = [detect(f) for f in frames]
    del frames

    p["stitch"] = {**p["stitch"], "enabled": False}

    def run():
        tracker = t2.ParticleTracker(n_fish, p, np.random.default_rng(int(p["seed"])), single)
        return t2._run(tracker, obs, p, None)

    run()  # compiled kernels loaded, caches warm
    c0 = time.process_time()
    run()
    filt_cpu = (time.process_time() - c0) / n
    prof = cProfile.Profile()
    prof.enable()
    run()
    prof.disable()
    kernels = sum(
        tt
        for (file, _, name), (_, _, tt, _, _) in pstats.Stats(prof).stats.items()
        if file.endswith("kernels.py") and name.startswith("_")  # the compiled functions
    )
    return {
        "frames": n,
        "decode_wall": 1e3 * dec_wall,
        "decode_cpu": 1e3 * dec_cpu,
        "detect": 1e3 * det_cpu,
        "filter": 1e3 * filt_cpu,
        "kernels": 1e3 * kernels / n,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames per video")
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    logging.disable(logging.INFO)
    from zf3d.synth import make_experiment

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        videos = []
        for n in (5, 10):
            exp = make_experiment(Path(tmp) / f"s{n}", fish=n, frames=a.frames, mono=True,
                                  seed=n, image_size=(1280, 1024), n_boards=0)  # fmt: skip
            videos.append((f"synthetic {n} fish 1280x1024", exp / "videos" / "top.mp4", n, 0.5))
        for name, rel, n, target in [
            ("fish100 sampleVideo 1024x1024", "fish100/sampleVideo.mp4", 100, 0.25),
            ("idtracker test_A 1160x938", "idtracker/test_A.avi", 8, 0.5),
        ]:
            if (DATA / rel).is_file():
                videos.append((name, DATA / rel, n, target))
        for name, path, n, target in videos:
            m = measure(path, n, a.frames)
            floor_k = max((m["decode_cpu"] + m["detect"] + m["kernels"]) / 2, m["kernels"])
            floor_f = max((m["decode_cpu"] + m["detect"] + m["filter"]) / 2, m["filter"])
            rows.append((name, m, m["decode_wall"] / floor_k, m["decode_wall"] / floor_f, target))
            print(f"{name}: {m}", file=sys.stderr, flush=True)
    lines = [
        f"track2d's CPU floor per frame (ms), {time.strftime('%Y-%m-%d')}, "
        f"`python benchmarks/cpu_floor.py --frames {a.frames}`",
        "",
        "| video | frames | decode wall | decode CPU | detection CPU | filter CPU | of it kernels "
        "| ratio bound, kernels only | ratio bound, today's filter | issue 7's target |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m, bk, bf, target in rows:
        lines.append(
            f"| {name} | {m['frames']} | {m['decode_wall']:.2f} | {m['decode_cpu']:.2f} "
            f"| {m['detect']:.2f} | {m['filter']:.2f} | {m['kernels']:.2f} | {bk:.2f} | {bf:.2f} "
            f"| {target} |"
        )
    print("\n".join(lines))


if __name__ == "__main__":
    main()

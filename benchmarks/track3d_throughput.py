"""Throughput of ``fuse3d.method: track3d`` against decoding both views, on one recording.

Prints a Markdown table with, on the same synthetic stereo recording (both views, frames/s
counted as frame pairs per second):

- decode only: both views' frames read to grey as ``FrameSource`` reads them, one after
  the other (the floor of any stage that reads the videos);
- decode + detection: :func:`zf3d.track3d.label_stream` (background model and label
  images of both views, as the stage detects);
- the filter alone: :func:`zf3d.track3d.track_labels` on label images held in memory;
- the stage: :func:`zf3d.track3d.track` (detection runs ahead in a thread while the
  filter works; then the backward run over the kept label images), and its ratio to
  decoding; and the stage with ``backward: false``.

The recording is one of ``benchmarks/stereo_sets.py``'s (same cache, made and 2D-tracked
there if absent): ``--fish`` fish, synthetic seed ``--seed``, ``--frames`` frames.

Usage::

    python benchmarks/track3d_throughput.py [--fish 10] [--seed 21] [--frames 600]
        [--cache DIR]
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from stereo_sets import FPS, VIEWS, _make, _track  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=str(REPO / "results" / "stereo_sets"))
    ap.add_argument("--fish", type=int, default=10)
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--frames", type=int, default=600)
    a = ap.parse_args()
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    import numpy as np
    import pandas as pd

    from zf3d import track3d
    from zf3d.fuse3d import fuse
    from zf3d.io.calibration import read_calibration
    from zf3d.io.video import FrameSource

    exp = Path(a.cache) / f"stereo{a.fish}_seed{a.seed}_{a.frames}f"
    _make((exp, a.fish, a.frames, a.seed))
    for v in VIEWS:
        _track((exp, v, a.fish, 0))
    group = read_calibration(exp / "gt" / "cameras.yaml")
    tracks = {v: pd.read_csv(exp / "tracks2d_seed0" / f"{v}.csv") for v in VIEWS}
    linked = fuse(group, tracks, a.fish, FPS, {})

    def sources():
        return [FrameSource(exp / "videos" / f"{v}.mp4") for v in group.names]

    rows = []
    t0 = time.perf_counter()
    n = sum(1 for src in sources() for _ in src) // len(VIEWS)
    decode = n / (time.perf_counter() - t0)
    rows.append(("decode only (both views, one after the other)", decode))
    t0 = time.perf_counter()
    labels = list(track3d.label_stream(sources(), None, a.fish))
    rows.append(("decode + detection (`label_stream`)", len(labels) / (time.perf_counter() - t0)))
    start, velocity = track3d.start_from(linked, a.fish, FPS)
    length, width = track3d.body_sizes(group, linked, tracks, a.fish, FPS)
    points = track3d.linked_points(linked, tracks)
    p = {k: v for k, v in track3d.DEFAULTS.items() if k != "width_scale"}
    width = width * track3d.DEFAULTS["width_scale"]
    # compile the kernels first (numba caches them; a fresh clone compiles once)
    track3d.track_labels(group, labels[:2], start, velocity, length, width, p,
                         np.random.default_rng(0), points=points)  # fmt: skip
    t0 = time.perf_counter()
    track3d.track_labels(group, labels, start, velocity, length, width, p,
                         np.random.default_rng(0), points=points)  # fmt: skip
    rows.append(("the filter alone (label images in memory)", n / (time.perf_counter() - t0)))
    del labels
    for name, params in (
        ("the stage (`track3d.track`, detection in a thread; forward and backward)", {}),
        ("the stage, forward only (`backward: false`)", {"backward": False}),
    ):
        t0 = time.perf_counter()
        track3d.track(group, sources(), linked, tracks, a.fish, FPS, params, None, 30.0)
        rows.append((name, n / (time.perf_counter() - t0)))
    print(
        f"track3d throughput, {time.strftime('%Y-%m-%d')}, {os.cpu_count()} cores, `python "
        f"benchmarks/track3d_throughput.py --fish {a.fish} --seed {a.seed} --frames "
        f"{a.frames}`: {a.fish} fish, {n} frames of two 640 x 512 views\n"
    )
    print("| measured | frame pairs/s | / decode only |\n|---|---|---|")
    for name, fps in rows:
        print(f"| {name} | {fps:.1f} | {fps / decode:.2f} |")


if __name__ == "__main__":
    main()

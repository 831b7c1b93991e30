"""3D stages on a set of synthetic stereo recordings: an A/B test bed for ``fuse3d`` changes.

One video's 3D IDF1 moves by 0.1-0.2 with single identity decisions, so a change to the
3D linker is judged on several recordings: ``--fish5`` stereo sets of 5 fish (synthetic
seeds ``--seed5`` onwards) and ``--fish10`` of 10 fish (``--seed10`` onwards), each
``--frames`` long, rendered by :func:`zf3d.synth.make_experiment` without calibration
boards (the true cameras of ``gt/cameras.yaml`` stand in for a calibration). With
``--calibrated`` each recording is calibrated once from its rendered boards (``zf3d
calibrate``, kept as ``cal/calibration.yaml``) and the 3D stages use that, as the workflow
does: ``track3d`` does worse with a real calibration than with the true cameras, so tune
it that way (docs/benchmarks.md). Every view is 2D-tracked once
(:func:`zf3d.track2d.track_source`, tracker seed ``--tracker-seed``) and kept in
``--cache``, so later runs only fuse. Then :func:`zf3d.fuse3d.fuse` runs with each
``--params`` given (JSON, the ``fuse3d`` section; default: the defaults, whose ``method:
auto`` is ``track3d`` here, as every view has a video; ``{"method": "link"}`` for the
other) and
:func:`zf3d.evaluate.evaluate` scores the 3D tracks at 10 mm. Prints a Markdown table: per
parameter set, MOTA / IDF1 / ID switches / RMSE per recording and the means per fish count.

Usage::

    python benchmarks/stereo_sets.py [--cache DIR] [--fish5 6] [--fish10 4] [--frames 600]
        [--params '{}' '{"method": "link"}' ...] [--calibrated] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VIEWS = ("top", "front")
FPS = 30.0  # make_experiment's default frame rate


def _make(job: tuple) -> str:
    from zf3d.synth import make_experiment

    out, fish, frames, seed = job
    if not (out / "gt" / "tracks3d.csv").is_file():
        make_experiment(out, fish=fish, frames=frames, seed=seed, n_boards=0)
    return out.name


def _calibrate(job: tuple) -> str:
    """``exp/cal/calibration.yaml`` from the recording's boards, rendered again (the same
    seed gives the same cameras) into a scratch folder that is removed afterwards."""
    import shutil
    import subprocess
    import tempfile

    from zf3d.synth import make_experiment

    exp, fish, frames, seed = job
    out = exp / "cal" / "calibration.yaml"
    if out.is_file():
        return exp.name
    with tempfile.TemporaryDirectory(dir=exp.parent) as tmp:
        boards = make_experiment(Path(tmp) / exp.name, fish=fish, frames=frames, seed=seed)
        if (boards / "gt" / "cameras.yaml").read_text() != (
            exp / "gt" / "cameras.yaml"
        ).read_text():
            raise SystemExit(f"{exp}: rendering seed {seed} again gave other cameras")
        cmd = [
            sys.executable,
            "-m",
            "zf3d",
            "calibrate",
            str(boards),
            "--out",
            str(Path(tmp) / "cal"),
        ]
        subprocess.run(cmd, check=True, capture_output=True)
        out.parent.mkdir(exist_ok=True)
        shutil.copy(Path(tmp) / "cal" / "calibration.yaml", out)
    return exp.name


def _track(job: tuple) -> str:
    from zf3d.io.tables import write_table
    from zf3d.io.video import FrameSource
    from zf3d.track2d import track_source

    exp, view, fish, seed = job
    out = exp / f"tracks2d_seed{seed}" / f"{view}.csv"
    if not out.is_file():
        df = track_source(FrameSource(exp / "videos" / f"{view}.mp4"), fish, {"seed": seed})
        write_table(df, out)
    return f"{exp.name}/{view}"


def _fuse(job: tuple) -> tuple:
    import pandas as pd

    from zf3d.evaluate import evaluate
    from zf3d.fuse3d import fuse
    from zf3d.io.calibration import read_calibration
    from zf3d.io.video import FrameSource

    exp, fish, seed, params, calibrated = job
    group = read_calibration(exp / ("cal/calibration.yaml" if calibrated else "gt/cameras.yaml"))
    tracks = {v: pd.read_csv(exp / f"tracks2d_seed{seed}" / f"{v}.csv") for v in VIEWS}
    # method track3d (auto's choice) reads the videos (detection with the track2d defaults)
    sources = [FrameSource(exp / "videos" / f"{v}.mp4") for v in group.names]
    res = fuse(group, tracks, fish, FPS, params, sources)
    m = evaluate(
        res[["frame", "id", "x", "y", "z"]], pd.read_csv(exp / "gt" / "tracks3d.csv"), 10.0
    )
    return m["mota"], m["idf1"], m["num_switches"], m["rmse"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=str(REPO / "results" / "stereo_sets"))
    ap.add_argument("--fish5", type=int, default=6, help="number of 5-fish recordings")
    ap.add_argument("--fish10", type=int, default=4, help="number of 10-fish recordings")
    ap.add_argument("--seed5", type=int, default=11)
    ap.add_argument("--seed10", type=int, default=21)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--tracker-seed", type=int, default=0)
    ap.add_argument("--params", nargs="+", default=["{}"], help="fuse3d sections (JSON)")
    ap.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate each recording from its boards and use that, not the true cameras",
    )
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    try:
        params = [json.loads(p) for p in a.params]
    except json.JSONDecodeError as exc:  # a usage error: one line, exit status 1
        raise SystemExit(
            f'--params: not JSON ({exc}); e.g. --params {{"pairing_gate": 0}}'
        ) from None
    from zf3d.fuse3d import DEFAULTS

    for p in params:
        if not isinstance(p, dict):
            raise SystemExit(f"--params {json.dumps(p)}: must be a JSON object (fuse3d keys)")
        bad = sorted(set(p) - set(DEFAULTS))
        if bad:
            raise SystemExit(
                f"--params {json.dumps(p)}: unknown fuse3d key(s) {bad}; known: {sorted(DEFAULTS)}"
            )
    cache = Path(a.cache)
    sets = [(5, a.seed5 + k) for k in range(a.fish5)] + [
        (10, a.seed10 + k) for k in range(a.fish10)
    ]
    exps = [(cache / f"stereo{n}_seed{s}_{a.frames}f", n, s) for n, s in sets]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        list(ex.map(_make, [(e, n, a.frames, s) for e, n, s in exps]))
        jobs = [(e, v, n, a.tracker_seed) for e, n, _ in exps for v in VIEWS]
        list(ex.map(_track, jobs))
        if a.calibrated:
            list(ex.map(_calibrate, [(e, n, a.frames, s) for e, n, s in exps]))
        print(
            f"recordings and 2D tracks ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr
        )
        results = []
        for p in params:
            t1 = time.perf_counter()
            fuse_jobs = [(e, n, a.tracker_seed, p, a.calibrated) for e, n, _ in exps]
            results.append(list(ex.map(_fuse, fuse_jobs)))
            print(f"fuse {json.dumps(p)}: {time.perf_counter() - t1:.0f} s", file=sys.stderr)
    lines = [
        f"3D on synthetic stereo sets, {time.strftime('%Y-%m-%d')}, `python "
        f"benchmarks/stereo_sets.py --fish5 {a.fish5} --fish10 {a.fish10} --seed5 {a.seed5} "
        f"--seed10 {a.seed10} --frames {a.frames} --tracker-seed {a.tracker_seed}"
        f"{' --calibrated' if a.calibrated else ''}`; "
        "MOTA / IDF1 / ID switches at 10 mm / RMSE of the matches (mm)",
        "",
        "| fuse3d | "
        + " | ".join(f"{n} fish, seed {s}" for n, s in sets)
        + " | mean 5 fish | mean 10 fish |",
        "|---" * (len(sets) + 3) + "|",
    ]
    for p, res in zip(params, results, strict=True):
        cells = [f"{m:.3f} / {i:.3f} / {sw} / {e:.2f}" for m, i, sw, e in res]
        for n in (5, 10):
            r = [x for x, (fish, _) in zip(res, sets, strict=True) if fish == n]
            mean = [sum(col) / len(r) for col in zip(*r, strict=True)] if r else None
            cells.append("{:.3f} / {:.3f} / {:.1f} / {:.2f}".format(*mean) if r else "-")
        lines.append(f"| `{json.dumps(p)}` | " + " | ".join(cells) + " |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""How many identities the degraded 3D-ZeF detections leave to motion alone: an oracle bound.

The degradation of ``zef_degraded.py`` (same seed, same draws) is replayed with the truth
fish of every detection kept. Two fish are *apart* in a frame if some view has a detection
of each and they are not one merged detection. A stretch of frames where a pair is never
apart (merged in both views, or merged in one and dropped in the other, ...) carries no
information on which fish is which, beyond the pair's mean.

The oracle tracks every fish exactly wherever it is apart from the others, and decides each
such stretch from the truth's own 3D state (position, and velocity fitted over
+-``--vel-frames``) at its two ends: under white-noise acceleration, the same for both fish,
the pair's difference is itself white-noise acceleration and independent of their mean, so
the likelier hypothesis (the fish continue, or they exchange) is the one whose end state
lies at the smaller Mahalanobis distance from the start state's prediction. The acceleration
size cancels out of that comparison. A wrong decision exchanges the two identities from
the end of the stretch on.

The oracle's tracks sit on the truth points (identities as decided), scored with
``zf3d.evaluate`` at 5 mm as the benchmark is. A tracker with real ends (noisy and merged
detections around the stretch) can only do worse on these stretches; what it could do
better is use a motion model truer than white-noise acceleration.

Usage::

    python benchmarks/zef_oracle.py [--seeds 0 1 2] [--noise 2] [--drop 0.1] [--merge-px 60]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO.parent))

from zef_degraded import DATA, _fish_of_detections, degrade  # noqa: E402


def detection_of(deg: pd.DataFrame) -> dict:
    """(frame, fish) -> index of the degraded detection that stands for the fish."""
    out = {}
    for i, (f, mem) in enumerate(zip(deg["frame"], deg["members"], strict=True)):
        for fish in mem:
            out[(int(f), fish)] = i
    return out


def apart_mask(frames: np.ndarray, i: int, j: int, det_of: list[dict]) -> np.ndarray:
    """Boolean per frame: some view has a detection of fish i and one of fish j, not the same."""
    out = np.zeros(len(frames), bool)
    for d in det_of:
        a = np.array([d.get((int(f), i), -1) for f in frames])
        b = np.array([d.get((int(f), j), -2) for f in frames])
        out |= (a >= 0) & (b >= 0) & (a != b)
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal [start, end) runs of True."""
    m = np.concatenate([[False], mask, [False]]).astype(int)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def state(track: np.ndarray, k: int, half: int) -> np.ndarray:
    """Position at index k and velocity (least squares over +-half), mm and mm/frame."""
    lo, hi = max(k - half, 0), min(k + half + 1, len(track))
    t = np.arange(lo, hi) - k
    seg = track[lo:hi]
    v = (t[:, None] * (seg - seg.mean(axis=0))).sum(axis=0) / max((t * (t - t.mean())).sum(), 1)
    return np.concatenate([track[k], v])


def mahalanobis(x0: np.ndarray, x1: np.ndarray, gap: int) -> float:
    """Squared distance of state x1 from x0's constant-velocity prediction, per unit of q.

    ``x0``, ``x1``: position and velocity, shape (2 * dims,).
    """
    T = float(gap)
    Q = np.array([[T**3 / 3, T**2 / 2], [T**2 / 2, T]])
    Qi = np.linalg.inv(Q)
    k = len(x0) // 2
    r = x1.reshape(2, k) - np.stack([x0[:k] + T * x0[k:], x0[k:]])
    return float(np.einsum("ia,ij,ja->", r, Qi, r))


def oracle(
    gt: pd.DataFrame,
    apart,
    half: int,
    min_run: int,
    end_noise: float = 0.0,
    rng: np.random.Generator | None = None,
    columns: tuple[str, ...] = ("x", "y", "z"),
):
    """The oracle's decisions and its relabelled truth.

    ``apart(frames, i, j)``: boolean per frame, fish i and j told apart there.
    ``end_noise``: Gaussian noise on the truth positions the decisions see (not on the
    scored tracks), in the units of ``columns``, drawn from ``rng``.

    Returns
    -------
    decisions : list of dict
        One per stretch: pair, first frame, length, right (bool).
    res : DataFrame
        The truth table with ``id`` as the oracle labels it.
    """
    fish = sorted(gt["id"].unique())
    pos = {f: g.set_index("frame")[list(columns)] for f, g in gt.groupby("id")}
    if end_noise > 0:
        pos = {f: p + rng.normal(0.0, end_noise, p.shape) for f, p in pos.items()}
    events = []
    for a_i, i in enumerate(fish):
        for j in fish[a_i + 1 :]:
            common = pos[i].index.intersection(pos[j].index).to_numpy()
            if len(common) < 3:
                continue
            told = apart(common, i, j)
            # A stretch must lie between two frames where the pair is apart, in a run
            # of consecutive frames (gaps in the truth cut it).
            consecutive = np.diff(common) == 1
            for s, e in runs(~told):
                if s == 0 or e == len(common) or e - s < min_run:
                    continue
                if not consecutive[s - 1 : e].all():
                    continue
                di = pos[i].loc[common].to_numpy() - pos[j].loc[common].to_numpy()
                x0 = state(di, s - 1, half)
                x1 = state(di, e, half)
                keep = mahalanobis(x0, x1, e - s + 1)
                swap = mahalanobis(x0, -x1, e - s + 1)
                events.append(
                    {
                        "i": i,
                        "j": j,
                        "frame": int(common[s]),
                        "end": int(common[e]),
                        "frames": int(e - s),
                        "right": keep <= swap,
                        "margin": 0.5 * abs(swap - keep),
                    }
                )
    events.sort(key=lambda d: d["end"])
    label = {f: f for f in fish}  # truth fish -> oracle id, changing at wrong decisions
    res = gt.copy()
    ids = res["id"].to_numpy().copy()
    frames = res["frame"].to_numpy()
    for ev in events:
        if ev["right"]:
            continue
        i, j = ev["i"], ev["j"]
        label[i], label[j] = label[j], label[i]
        later = frames >= ev["end"]
        new = ids.copy()
        for f in (i, j):
            new[later & (res["id"].to_numpy() == f)] = label[f]
        ids = new
    res["id"] = ids
    return events, res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--noise", type=float, default=2.0)
    ap.add_argument("--drop", type=float, default=0.1)
    ap.add_argument("--merge-px", type=float, default=60.0)
    ap.add_argument("--vel-frames", type=int, default=3, help="velocity fitted over +- this")
    ap.add_argument("--min-run", type=int, default=1, help="shortest stretch counted, frames")
    ap.add_argument(
        "--end-noise", type=float, default=0.0, help="mm of noise on the points decisions see"
    )
    a = ap.parse_args()
    logging.disable(logging.INFO)
    from zf3d.evaluate import evaluate
    from zf3d.io.calibration import read_calibration
    from zf3d.io.zef import import_sequence

    if not DATA.is_dir():
        raise SystemExit(f"{DATA} is absent")
    print(
        f"3D-ZeF oracle: degradation noise {a.noise} px, {100 * a.drop:.0f} % dropped, "
        f"merged within {a.merge_px} px; velocity over +-{a.vel_frames} frames; "
        f"{a.end_noise} mm of noise on the decisions' points\n"
    )
    print(
        "| sequence | seed | stretches | frames (median, max) | margin < 1 / < 3 nats "
        "| wrong | MOTA | IDF1 | switches |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for seq in sorted(p for p in DATA.iterdir() if (p / "gt.txt").is_file()):
            exp = import_sequence(seq, Path(tmp) / seq.name)
            group = read_calibration(exp / "calibration.yaml")
            gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
            for seed in a.seeds:
                rng = np.random.default_rng(seed)
                det_of = []
                for v in group.names:
                    det = pd.read_csv(exp / "detections" / f"{v}.csv")
                    gt2d = pd.read_csv(exp / "gt" / "tracks2d" / f"{v}.csv")
                    det["fish"] = _fish_of_detections(det, gt2d)
                    deg = degrade(det, rng, a.noise, a.drop, a.merge_px)
                    det_of.append(detection_of(deg))
                events, res = oracle(
                    gt,
                    lambda fr, i, j, det_of=det_of: apart_mask(fr, i, j, det_of),
                    a.vel_frames,
                    a.min_run,
                    a.end_noise,
                    np.random.default_rng(seed),
                )
                m = evaluate(res, gt, 5.0)
                n = [e["frames"] for e in events]
                wrong = [e for e in events if not e["right"]]
                margin = np.array([e["margin"] for e in events])
                print(
                    f"| {seq.name} | {seed} | {len(events)} | "
                    f"{np.median(n) if n else 0:.0f}, {max(n) if n else 0} | "
                    f"{(margin < 1).sum()} / {(margin < 3).sum()} | {len(wrong)} | "
                    f"{m['mota']:.3f} | {m['idf1']:.3f} | {m['num_switches']} |",
                    flush=True,
                )
                for e in wrong:
                    print(
                        f"  wrong: fish {e['i']}-{e['j']} frames {e['frame']}-{e['end']} "
                        f"({e['frames']} frames), margin {e['margin']:.1f}",
                        file=sys.stderr,
                    )


if __name__ == "__main__":
    main()

"""How many of ``fuse3d.relink``'s link decisions are wrong, against the truth.

3D IDF1 over one recording moves by 0.1-0.2 with single identity decisions; the number of
wrong links is a steadier measure of a change to the relink. For every recording of the
``benchmarks/stereo_sets.py`` cache (its 2D tracks of ``--tracker-seed`` must be there),
this runs :func:`zf3d.fuse3d.fuse` with the true cameras (smoother off: it does not change
identities) and looks at the stitch inside ``relink``: its tracklets (runs of a fish alone
in a view) get the truth fish that most of their rows match (3D, Hungarian per frame, 10 mm);
a link, two tracklets that follow each other in one output chain, is wrong if their truth
fish differ. Rows outside tracklets (the interactions) are counted too: how many go to a
chain of another fish, judged against the fish of the chain's tracklets on either side of
the interaction (rows in the gap of a wrong link, where the two sides differ, are counted
apart). Prints a Markdown table.

With ``--zef-seeds 0,1,2`` it judges the 3D-ZeF sequences of ``../shared/data/3dzef``
instead, from their head points degraded as in ``benchmarks/zef_degraded.py`` (its default
noise, drop and merge; one run per degradation seed).

Usage::

    python benchmarks/relink_links.py [--cache results/stereo_sets] [--sets stereo10_*]
        [--tracker-seed 0] [--params '{}']
    python benchmarks/relink_links.py --zef-seeds 0,1,2 [--params '{}'] [--list-wrong]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

log = logging.getLogger("relink_links")

REPO = Path(__file__).resolve().parents[1]
VIEWS = ("top", "front")
FPS = 30.0
MATCH_MM = 10.0
ZEF = REPO.parent / "shared" / "data" / "3dzef"
ZEF_FPS = 60.0
ZEF_DEGRADATION = (2.0, 0.1, 60.0)  # zef_degraded.py's defaults: noise px, dropped, merge px


def _truth_ids(rows: pd.DataFrame, gt: pd.DataFrame) -> np.ndarray:
    """Truth id of every row (frame, x, y, z; mm), -1 where none is within MATCH_MM."""
    out = np.full(len(rows), -1)
    xyz = rows[["x", "y", "z"]].to_numpy(float)
    gt_by_frame = {f: g for f, g in gt.groupby("frame")}
    for f, idx in rows.groupby("frame").indices.items():
        g = gt_by_frame.get(f)
        if g is None:
            continue
        d = np.linalg.norm(xyz[idx][:, None] - g[["x", "y", "z"]].to_numpy(float)[None], axis=-1)
        d = np.where(np.isfinite(d), d, 1e9)
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < MATCH_MM
        out[idx[r[ok]]] = g["id"].to_numpy()[c[ok]]
    return out


def _majority(values: pd.Series) -> int:
    return int(values.value_counts().index[0])


def relink_decisions(group, tracks: dict, n_fish: int, fps: float, params: dict) -> tuple:
    """Run :func:`zf3d.fuse3d.fuse` (smoother off) and keep the relink stitch's input and output.

    Returns ``(stitch input, stitch output)``, or None when the relink did not run the stitch.
    """
    import zf3d.stitch as st
    from zf3d.fuse3d import fuse

    seen = {}
    stitch = st.stitch

    def recording_stitch(df, *args, **kwargs):  # relink's call: keep its input and output
        seen["in"] = df.sort_values(["frame", "id"], kind="stable").reset_index(drop=True)
        seen["out"] = stitch(df, *args, **kwargs)
        return seen["out"]

    st.stitch = recording_stitch
    try:
        fuse(group, tracks, n_fish, fps, {**params, "smoother": {"enabled": False}})
    finally:
        st.stitch = stitch
    # (relink imports the stitch when it runs: a call shows here)
    return (seen["in"], seen["out"]) if "in" in seen else None


def judge(name: str, decisions: tuple | None, gt: pd.DataFrame) -> dict:
    """Link and interaction-row figures of one recording's relink against the truth."""
    import zf3d.stitch as st

    if decisions is None:
        log.warning("%s: relink did not run the stitch (relink off, or no fish alone)", name)
        return {"recording": name, "tracklets": 0}
    df, out = decisions
    lab = pd.Series(st.tracklet_labels(df), index=df["_row"].to_numpy())
    real = ~df["_fill"].to_numpy(bool)  # (interpolated rows take no truth fish's match)
    truth = pd.Series(-1, index=df["_row"].to_numpy())
    truth[real] = _truth_ids(df[real], gt)
    rows = out[~out["_fill"].to_numpy(bool)]
    rows = rows.assign(
        lab=lab.reindex(rows["_row"]).to_numpy(), t=truth.reindex(rows["_row"]).to_numpy()
    )
    known = rows[rows["t"] >= 0]
    in_tl = known[known["lab"] >= 0]
    fish_of = in_tl.groupby("lab")["t"].agg(_majority)
    purity = float((in_tl["t"].to_numpy() == fish_of.reindex(in_tl["lab"]).to_numpy()).mean())
    # links: consecutive tracklets of one output chain
    chain = (
        rows[rows["lab"] >= 0]
        .groupby("lab")
        .agg(id=("id", "first"), t0=("frame", "min"), t1=("frame", "max"))
    )
    chain = chain.sort_values(["id", "t0"])
    same_chain = chain["id"].to_numpy()[1:] == chain["id"].to_numpy()[:-1]
    fa = fish_of.reindex(chain.index[:-1]).to_numpy()
    fb = fish_of.reindex(chain.index[1:]).to_numpy()
    judged = same_chain & np.isfinite(fa) & np.isfinite(fb)
    wrong = judged & (fa != fb)
    listed = [
        f"{name}: id {int(chain['id'].iat[k])}, frames {chain['t0'].iat[k]}-{chain['t1'].iat[k]} "
        f"(fish {int(fa[k])}) -> {chain['t0'].iat[k + 1]}-{chain['t1'].iat[k + 1]} "
        f"(fish {int(fb[k])})"
        for k in np.flatnonzero(wrong)
    ]
    # rows in interactions, against the fish of the chain's tracklets on either side (the
    # one side before the first tracklet or after the last): where both sides are one
    # fish, a row of another fish was given to the wrong chain; in the gap of a wrong link
    # it cannot be judged (counted apart)
    side = rows.assign(f=rows["lab"].map(fish_of)).sort_values(["id", "frame"], kind="stable")
    before = side.groupby("id")["f"].ffill()
    after = side.groupby("id")["f"].bfill()
    gap = (side["lab"] < 0) & (side["t"] >= 0) & (before.notna() | after.notna())
    ref_b, ref_a = before.fillna(after)[gap], after.fillna(before)[gap]
    t_gap = side.loc[gap, "t"]
    on_wrong_link = (ref_b != ref_a).to_numpy()
    gap_wrong = (~on_wrong_link) & (t_gap != ref_b).to_numpy()
    return {
        "recording": name,
        "tracklets": int(len(fish_of)),
        "purity": purity,
        "links": int(judged.sum()),
        "wrong": int(wrong.sum()),
        "rows": int(len(known)),
        "gap_rows": int(gap.sum()),
        "gap_wrong": int(gap_wrong.sum()),
        "gap_on_wrong_links": int(on_wrong_link.sum()),
        "wrong_links": listed,
    }


def score(exp: Path, tracker_seed: int, params: dict) -> dict:
    """One recording of the stereo_sets cache: true cameras, its cached 2D tracks."""
    from zf3d.io.calibration import read_calibration

    group = read_calibration(exp / "gt" / "cameras.yaml")
    tracks = {v: pd.read_csv(exp / f"tracks2d_seed{tracker_seed}" / f"{v}.csv") for v in VIEWS}
    gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
    return judge(
        exp.name, relink_decisions(group, tracks, int(gt["id"].nunique()), FPS, params), gt
    )


def score_zef(seq: Path, tmp: Path, seed: int, params: dict) -> dict:
    """One 3D-ZeF sequence from detections degraded as in ``zef_degraded.py`` (``seed``)."""
    from zef_degraded import degrade

    from zf3d.io.calibration import read_calibration
    from zf3d.io.zef import import_sequence
    from zf3d.track2d import unlinked_detections

    exp = tmp / seq.name
    if not (exp / "calibration.yaml").is_file():
        import_sequence(seq, exp)
    group = read_calibration(exp / "calibration.yaml")
    gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
    rng = np.random.default_rng(seed)
    tracks = {
        v: unlinked_detections(
            degrade(pd.read_csv(exp / "detections" / f"{v}.csv"), rng, *ZEF_DEGRADATION)
        )
        for v in group.names
    }
    decisions = relink_decisions(group, tracks, int(gt["id"].nunique()), ZEF_FPS, params)
    return judge(f"3D-ZeF {seq.name}, degradation seed {seed}", decisions, gt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=str(REPO / "results" / "stereo_sets"))
    ap.add_argument("--sets", default="stereo*", help="glob of recording folders in the cache")
    ap.add_argument("--tracker-seed", type=int, default=0)
    ap.add_argument("--params", default="{}", help="fuse3d section (JSON)")
    ap.add_argument(
        "--zef-seeds",
        help="instead: the 3D-ZeF sequences from degraded detections, these degradation "
        "seeds (e.g. 0,1,2)",
    )
    ap.add_argument(
        "--list-wrong",
        action="store_true",
        help="also list every wrong link (the two tracklets' frames and truth fish)",
    )
    a = ap.parse_args()
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "benchmarks"))
    os.environ.setdefault("TQDM_DISABLE", "1")
    logging.disable(logging.INFO)
    try:
        params = json.loads(a.params)
    except json.JSONDecodeError as exc:
        raise SystemExit(
            f"--params: not JSON ({exc}); e.g. --params '{{\"appearance\": false}}'"
        ) from None
    if a.zef_seeds is not None:
        if not ZEF.is_dir():
            raise SystemExit(f"{ZEF} is absent")
        try:
            seeds = [int(x) for x in a.zef_seeds.split(",")]
        except ValueError:
            raise SystemExit(f"--zef-seeds {a.zef_seeds!r}: integers separated by commas") from None
        seqs = sorted(p for p in ZEF.iterdir() if (p / "gt.txt").is_file())
        with tempfile.TemporaryDirectory() as tmp:
            res = [score_zef(q, Path(tmp), k, params) for q in seqs for k in seeds]
        command = f"--zef-seeds {a.zef_seeds}"
    else:
        res, command = _stereo_sets(a, params), f"--sets '{a.sets}' --tracker-seed {a.tracker_seed}"
    _print_table(res, command, params)
    if a.list_wrong:
        print("\nWrong links (output id; the tracklet before and after; their truth fish):\n")
        for r in res:
            for line in r.get("wrong_links", []):
                print(f"- {line}")


def _stereo_sets(a, params: dict) -> list[dict]:
    exps = sorted(
        e
        for e in Path(a.cache).glob(a.sets)
        if (e / f"tracks2d_seed{a.tracker_seed}").is_dir() and (e / "gt" / "cameras.yaml").is_file()
    )
    if not exps:
        raise SystemExit(
            f"{a.cache}: no recording {a.sets!r} with 2D tracks of tracker seed {a.tracker_seed}; "
            "make them with benchmarks/stereo_sets.py first"
        )
    return [score(e, a.tracker_seed, params) for e in exps]


def _print_table(res: list[dict], command: str, params: dict) -> None:
    print(
        f"relink's links against the truth, `python benchmarks/relink_links.py {command} "
        f"--params '{json.dumps(params)}'`\n"
    )
    print(
        "| recording | tracklets | purity | links | wrong links "
        "| interaction rows (of rows matched to a fish) | of them another fish's "
        "| in wrong links' gaps |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in res:
        if not r["tracklets"]:
            print(f"| {r['recording']} | 0 | | | | | | |")
            continue
        print(
            f"| {r['recording']} | {r['tracklets']} | {r['purity']:.3f} | {r['links']} | "
            f"{r['wrong']} | {r['gap_rows']} of {r['rows']} | {r['gap_wrong']} "
            f"| {r['gap_on_wrong_links']} |"
        )
    keys = ("links", "wrong", "gap_rows", "gap_wrong", "gap_on_wrong_links")
    tot = {k: sum(r.get(k, 0) for r in res) for k in keys}
    print(
        f"| all | | | {tot['links']} | {tot['wrong']} | {tot['gap_rows']} | {tot['gap_wrong']} "
        f"| {tot['gap_on_wrong_links']} |"
    )


if __name__ == "__main__":
    main()

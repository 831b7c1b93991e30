import numpy as np
import pandas as pd

from zf3d.evaluate import evaluate
from zf3d.fuse3d import associate, fuse, link, triangulate_pairs


def _scene(stereo_group, n_fish=4, n_frames=90, seed=0):
    """Fish moving on smooth curves; 2D tracks = projections with per-view id permutations."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 30.0
    rows3, tracks = [], {v: [] for v in stereo_group.names}
    perms = {v: rng.permutation(n_fish) for v in stereo_group.names}
    for i in range(n_fish):
        c = rng.uniform([-80, -80, 520], [80, 80, 620])
        a = rng.uniform(10, 40, 3)
        w = rng.uniform(0.5, 1.5, 3)
        P = c + a * np.sin(w * t[:, None] + i)
        for f in range(n_frames):
            rows3.append({"frame": f, "id": i, "x": P[f, 0], "y": P[f, 1], "z": P[f, 2]})
        for v in stereo_group.names:
            px = stereo_group[v].project(P) + rng.normal(0, 0.2, (n_frames, 2))
            for f in range(n_frames):
                tracks[v].append({"frame": f, "id": int(perms[v][i]), "x": px[f, 0], "y": px[f, 1]})
    return pd.DataFrame(rows3), {v: pd.DataFrame(r) for v, r in tracks.items()}


def test_association_pairs_the_same_fish(stereo_group):
    gt, tracks = _scene(stereo_group)
    pairs = associate(stereo_group, tracks)
    pts = triangulate_pairs(stereo_group, tracks, pairs)
    assert len(pairs) == len(gt)
    assert pts["reproj_px"].median() < 0.5
    # Every triangulated point is within 1 mm of some true fish in its frame.
    merged = pts.merge(gt, on="frame", suffixes=("", "_gt"))
    d = np.linalg.norm(merged[["x", "y", "z"]].to_numpy() - merged[["x_gt", "y_gt", "z_gt"]].to_numpy(), axis=1)
    nearest = merged.assign(d=d).groupby(["frame", "id_top"])["d"].min()
    assert nearest.quantile(0.99) < 1.0


def test_link_keeps_n_identities_and_fuse_scores_well(stereo_group):
    gt, tracks = _scene(stereo_group)
    res = fuse(stereo_group, tracks, n_fish=4, fps=30.0)
    assert sorted(res["id"].unique()) == [0, 1, 2, 3]
    m = evaluate(res, gt, threshold=5.0)
    assert m["mota"] > 0.99 and m["idf1"] > 0.99 and m["num_switches"] == 0
    assert {"vx", "sigma_mm", "n_views", "reproj_px"} <= set(res.columns)


def test_link_never_exceeds_n_fish():
    rng = np.random.default_rng(3)
    rows = [
        {"frame": f, "id_top": k, "id_front": k, "x": x, "y": 0.0, "z": 0.0}
        for f in range(20)
        for k, x in enumerate(rng.uniform(0, 500, 6))
    ]
    out = link(pd.DataFrame(rows), n_fish=3, views=["top", "front"])
    assert out["id"].nunique() <= 3
    assert out.groupby("frame")["id"].nunique().max() <= 3

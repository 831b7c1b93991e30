import numpy as np
import pandas as pd
import pytest

from zf3d.evaluate import evaluate
from zf3d.fuse3d import associate, fuse, link3d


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
    xy = [
        tracks[v][tracks[v]["frame"] == 10].sort_values("id")[["x", "y"]].to_numpy()
        for v in ("top", "front")
    ]
    pairs = associate(stereo_group, xy, gate_mm=5.0)
    assert len(pairs) == 4
    ids_top = np.sort(tracks["top"]["id"].unique())[pairs[:, 0]]
    ids_front = np.sort(tracks["front"]["id"].unique())[pairs[:, 1]]
    # The scene's per-view permutations map a 3D fish to (top id, front id): recover them.
    truth = {}
    for i in range(4):
        t = tracks["top"][(tracks["top"]["frame"] == 10)]
        f = tracks["front"][(tracks["front"]["frame"] == 10)]
        P = gt[(gt["frame"] == 10) & (gt["id"] == i)][["x", "y", "z"]].to_numpy()
        pt = stereo_group["top"].project(P)[0]
        pf = stereo_group["front"].project(P)[0]
        a = int(t.iloc[np.argmin(np.linalg.norm(t[["x", "y"]].to_numpy() - pt, axis=1))]["id"])
        b = int(f.iloc[np.argmin(np.linalg.norm(f[["x", "y"]].to_numpy() - pf, axis=1))]["id"])
        truth[a] = b
    assert {int(a): int(b) for a, b in zip(ids_top, ids_front, strict=True)} == truth


def test_link3d_keeps_n_identities_and_fuse_scores_well(stereo_group):
    gt, tracks = _scene(stereo_group)
    linked = link3d(stereo_group, tracks, n_fish=4, fps=30.0)
    assert linked["id"].nunique() == 4 and linked.groupby("frame")["id"].nunique().max() == 4
    assert linked["reproj_px"].median() < 0.5
    res = fuse(stereo_group, tracks, n_fish=4, fps=30.0)
    assert sorted(res["id"].unique()) == [0, 1, 2, 3]
    m = evaluate(res, gt, threshold=5.0)
    assert m["mota"] > 0.99 and m["idf1"] > 0.99 and m["num_switches"] == 0
    assert {"vx", "sigma_mm", "n_views", "reproj_px", "id_top", "id_front"} <= set(res.columns)
    assert m["motp"] < 0.5  # mm


def test_link3d_never_exceeds_n_fish(stereo_group):
    gt, tracks = _scene(stereo_group, n_fish=6)
    linked = link3d(stereo_group, tracks, n_fish=3, fps=30.0)
    assert linked["id"].nunique() <= 3
    assert linked.groupby("frame")["id"].nunique().max() <= 3


def test_a_view_losing_a_fish_leaves_a_gap_the_smoother_bridges(stereo_group):
    gt, tracks = _scene(stereo_group)
    top = tracks["top"]
    drop = (top["frame"].between(40, 45)) & (top["id"] == top["id"].iloc[0])
    res = fuse(stereo_group, {**tracks, "top": top[~drop]}, n_fish=4, fps=30.0)
    assert res.groupby("frame")["id"].nunique().min() == 4
    m = evaluate(res, gt, threshold=5.0)
    assert m["num_switches"] == 0 and m["mota"] > 0.99


def test_relink_undoes_a_3d_swap_across_an_interaction():
    from zf3d.fuse3d import relink

    t = np.arange(41, dtype=float)
    a = np.stack([10 + 2.0 * t, 0.5 * t, 600 + 0.2 * t], axis=1)  # mm
    b = np.stack([90 - 2.0 * t, 0.5 * t + 0.1 * (t - 20), 601 - 0.2 * t], axis=1)
    merge = (t >= 16) & (t <= 24)  # both fish in one blob in both views
    rows, rows2d = [], []
    for f in range(t.size):
        for i, p in enumerate((a[f], b[f])):
            k = 1 - i if f > 24 else i  # the online linker swapped the 3D ids
            rows.append((f, k, *p, 2, 0.5, i, i))
            for v in ("top", "front"):
                rows2d.append((v, f, i, 2 if merge[f] else 1))
    linked = pd.DataFrame(
        rows, columns=["frame", "id", "x", "y", "z", "n_views", "reproj_px", "id_top", "id_front"]
    )
    t2 = pd.DataFrame(rows2d, columns=["view", "frame", "id", "n_in_blob"])
    tracks = {v: g.drop(columns="view") for v, g in t2.groupby("view")}
    out = relink(linked, tracks)
    assert len(out) == len(linked)
    late, early = out[out.frame == 35], out[out.frame == 5]
    id_a_late = int(late.iloc[np.argmin(np.abs(late.x - a[35, 0]))]["id"])
    id_a_early = int(early.iloc[np.argmin(np.abs(early.x - a[5, 0]))]["id"])
    assert id_a_late == id_a_early  # the swap is undone
    # without isolated rows (external detections: no 2D identity) nothing changes
    unlinked = {v: g.assign(id=-1) for v, g in tracks.items()}
    pd.testing.assert_frame_equal(relink(linked, unlinked), linked)


def test_relabel_2d_gives_the_views_the_3d_identities():
    from zf3d.errors import Zf3dError
    from zf3d.fuse3d import relabel_2d

    t2 = pd.DataFrame(
        {"frame": np.repeat(np.arange(6), 2), "id": np.tile([0, 1], 6), "x": 1.0, "y": 2.0}
    )
    # 3D id 7 uses 2D id 1 except at frames 2 (coasting) and 5 (it took 2D id 0)
    rows = []
    for f in range(6):
        rows.append((f, 7, 0 if f == 5 else (-1 if f == 2 else 1)))
        rows.append((f, 3, 0 if f < 4 else -1))
    fused = pd.DataFrame(rows, columns=["frame", "id", "id_top"])
    out = relabel_2d(t2, fused, "top")
    get = {(int(r.frame), int(r.id2d)): int(r.id) for r in out.itertuples()}
    assert [get[(f, 1)] for f in range(6)] == [7, 7, 7, 7, 7, -1]  # gap filled; end unknown
    assert [get[(f, 0)] for f in range(6)] == [3, 3, 3, 3, -1, 7]  # 3 then 7: undecided between
    assert list(out.columns[:3]) == ["frame", "id", "id2d"] and len(out) == len(t2)
    with pytest.raises(Zf3dError, match="id_front"):
        relabel_2d(t2, fused, "front")

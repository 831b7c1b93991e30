import logging

import numpy as np
import pandas as pd
import pytest

from zf3d.errors import Zf3dError
from zf3d.evaluate import evaluate
from zf3d.fuse3d import associate, fuse, link3d
from zf3d.io.tables import covariance_columns, covariance_matrices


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
    assert res.attrs["method"] == "link"  # the default, auto, without videos
    assert sorted(res["id"].unique()) == [0, 1, 2, 3]
    m = evaluate(res, gt, threshold=5.0)
    assert m["mota"] > 0.99 and m["idf1"] > 0.99 and m["num_switches"] == 0
    assert {"vx", "sigma_mm", "n_views", "reproj_px", "id_top", "id_front"} <= set(res.columns)
    assert m["motp"] < 0.5  # mm


def test_resolve_method_auto_picks_track3d_only_with_every_video():
    from zf3d.fuse3d import resolve_method

    assert resolve_method("auto", videos=True) == "track3d"
    assert resolve_method("auto", videos=False) == "link"
    assert resolve_method("link", videos=True) == "link"
    assert resolve_method("track3d", videos=True) == "track3d"
    with pytest.raises(Zf3dError, match="use fuse3d.method: link"):
        resolve_method("track3d", videos=False)
    with pytest.raises(Zf3dError, match="'trak3d'; use one of auto, link, track3d"):
        resolve_method("trak3d", videos=True)


def test_method_track3d_without_the_videos_is_an_error(stereo_group):
    _, tracks = _scene(stereo_group, n_frames=30)
    with pytest.raises(Zf3dError, match="video"):
        fuse(stereo_group, tracks, n_fish=4, fps=30.0, params={"method": "track3d"})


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


def test_single_view_auto_takes_rays_from_detections_not_from_2d_tracks(stereo_group):
    gt, tracks = _scene(stereo_group)
    top = tracks["top"]
    drop = (top["frame"].between(40, 49)) & (top["id"] == top["id"].iloc[0])
    linked2d = {**tracks, "top": top[~drop]}
    unlinked = {v: t.assign(id=-1) for v, t in linked2d.items()}
    n_rays = {}
    for name, views in (("2d", linked2d), ("detections", unlinked)):
        for sv in ("auto", True, False):
            linked = link3d(stereo_group, views, n_fish=4, fps=30.0, params={"single_view": sv})
            n_rays[name, sv] = int((linked["n_views"] == 1).sum())
    assert n_rays["2d", "auto"] == n_rays["2d", False] == 0 and n_rays["2d", True] >= 5
    assert n_rays["detections", "auto"] == n_rays["detections", True] >= 5
    assert n_rays["detections", False] == 0
    with pytest.raises(Zf3dError, match="single_view"):
        link3d(stereo_group, linked2d, n_fish=4, fps=30.0, params={"single_view": "yes"})


def test_fused_covariance_is_long_along_the_ray_where_one_view_saw_the_fish(stereo_group):
    gt, tracks = _scene(stereo_group)
    top = tracks["top"]
    drop = (top["frame"].between(40, 49)) & (top["id"] == top["id"].iloc[0])
    one_view = {"single_view": True}
    res = fuse(stereo_group, {**tracks, "top": top[~drop]}, n_fish=4, fps=30.0, params=one_view)
    cov = covariance_matrices(res)
    assert np.isfinite(cov).all()
    np.testing.assert_allclose(res["sigma_mm"], np.sqrt(np.trace(cov, axis1=1, axis2=2) / 3))
    one = np.flatnonzero(res["n_views"].to_numpy() == 1)
    two = np.flatnonzero(res["n_views"].to_numpy() == 2)
    assert len(one) >= 5
    # Seen by the front camera alone: the long axis of the covariance is its ray.
    w, vec = np.linalg.eigh(cov[one])
    ray = res[["x", "y", "z"]].to_numpy()[one] - stereo_group["front"].center
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    assert (np.abs(np.einsum("ij,ij->i", vec[:, :, 2], ray)) > 0.95).all()
    # ... and longer than across it, and than any axis where both views saw the fish (the
    # motion prior bounds it: the scene's smooth curves give a small fitted acceleration).
    assert (w[:, 2] > 3 * w[:, 1]).all()
    assert np.median(w[:, 2]) > 3 * np.median(np.linalg.eigvalsh(cov[two])[:, 2])


def test_fuse_fits_the_smoother_noise_unless_told_not_to(stereo_group, caplog):
    gt, tracks = _scene(stereo_group)
    fitted = fuse(stereo_group, tracks, n_fish=4, fps=30.0).attrs["smoother"]
    # smooth sinusoids: far below the 3000 mm/s^2 default, and the noise is what it says
    assert 1.0 < fitted["accel_sigma_mm_s2"] < 1000.0 and fitted["measurement_scale"] >= 1.0
    fixed = {"smoother": {"fit_noise": False, "accel_sigma_mm_s2": 750.0}}
    res = fuse(stereo_group, tracks, n_fish=4, fps=30.0, params=fixed)
    assert res.attrs["smoother"] == {"accel_sigma_mm_s2": 750.0, "measurement_scale": 1.0}
    off = fuse(stereo_group, tracks, n_fish=4, fps=30.0, params={"smoother": {"enabled": False}})
    assert "smoother" not in off.attrs
    # Too short to fit: the configured noise, and a warning that says so.
    short = {v: t[t["frame"] < 6] for v, t in tracks.items()}
    with caplog.at_level(logging.WARNING, logger="zf3d.fuse3d"):
        res = fuse(stereo_group, short, n_fish=4, fps=30.0)
    assert res.attrs["smoother"]["accel_sigma_mm_s2"] == 3000.0
    assert "too few to fit the noise" in caplog.text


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
    # merged with more fish than the stitch's max_group (3) in every view (a shoal): the
    # linker's identities stand; a view where the blob holds two is a crossing again
    shoal = {
        v: t.assign(n_in_blob=np.where(t["n_in_blob"] == 2, n, 1))
        for (v, t), n in zip(tracks.items(), (4, 5), strict=True)
    }
    kept = relink(linked, shoal)
    by = ["frame", "id"]
    pd.testing.assert_frame_equal(
        kept.sort_values(by).reset_index(drop=True), linked.sort_values(by).reset_index(drop=True)
    )
    crossing = {**shoal, "front": tracks["front"]}
    out = relink(linked, crossing)
    late, early = out[out.frame == 35], out[out.frame == 5]
    assert int(late.iloc[np.argmin(np.abs(late.x - a[35, 0]))]["id"]) == id_a_early
    # external detections (no 2D identity): without link3d's ``shared`` flags nothing
    # changes; with them, a fish is alone where it is 10 mm from the other, and the swap
    # is undone as well
    unlinked = {v: g.assign(id=-1) for v, g in tracks.items()}
    pd.testing.assert_frame_equal(relink(linked, unlinked), linked)
    out = relink(linked.assign(shared=merge[linked["frame"]]), unlinked, near_mm=10.0)
    late, early = out[out.frame == 35], out[out.frame == 5]
    assert int(late.iloc[np.argmin(np.abs(late.x - a[35, 0]))]["id"]) == int(
        early.iloc[np.argmin(np.abs(early.x - a[5, 0]))]["id"]
    )
    # a dropped detection away from the other fish: the filled gap row is not returned,
    # and the decision is the same
    gap = linked[~((linked["frame"] == 8) & (linked["id"] == 0))]
    out = relink(gap.assign(shared=merge[gap["frame"]]), unlinked, near_mm=10.0)
    assert len(out) == len(gap) and (out.frame == 8).sum() == 1
    late, early = out[out.frame == 35], out[out.frame == 5]
    assert int(late.iloc[np.argmin(np.abs(late.x - a[35, 0]))]["id"]) == int(
        early.iloc[np.argmin(np.abs(early.x - a[5, 0]))]["id"]
    )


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


def test_assign_shared_lets_tracks_share_a_candidate_only_when_nothing_else_fits():
    from zf3d.fuse3d import _BIG, _assign_shared

    p = {"share_penalty_px": 10.0}
    # two tracks, one candidate in reach of both: both take it
    cost = np.array([[3.0, _BIG], [4.0, _BIG]])
    assert _assign_shared(cost, 2, p).tolist() == [0, 0]
    # a second candidate 6 px farther than the shared one: cheaper than sharing
    cost = np.array([[3.0, _BIG], [4.0, 10.0]])
    assert _assign_shared(cost, 2, p).tolist() == [0, 1]
    # capacity 1 (2D tracks with identities): never shared
    cost = np.array([[3.0, _BIG], [4.0, _BIG]])
    assert sorted(_assign_shared(cost, 1, p).tolist()) == [-1, 0]


def _points_to_detections(group, paths, hide=None):
    """Unlinked detections (id -1) per view from 3D paths {fish: (n_frames, 3)}.

    ``hide``: {(view, fish): frames} to drop, {(view, "merge"): frames} to merge all fish
    into one detection at their mean.
    """
    hide = hide or {}
    out = {}
    for v in group.names:
        rows = []
        px = {i: group[v].project(P) for i, P in paths.items()}
        for f in range(len(next(iter(px.values())))):
            pts = [px[i][f] for i in px if f not in hide.get((v, i), ())]
            if f in hide.get((v, "merge"), ()):
                pts = [np.mean(pts, axis=0)]
            rows += [{"frame": f, "id": -1, "x": q[0], "y": q[1]} for q in pts]
        out[v] = pd.DataFrame(rows)
    return out


def test_one_detection_standing_for_two_fish_measures_both(stereo_group):
    t = np.arange(80, dtype=float)
    a = np.stack([-40 + 1.0 * t, 0.0 * t, 560 + 0 * t], axis=1)
    b = np.stack([40 - 1.0 * t, 0.0 * t + 8.0, 575 + 0 * t], axis=1)
    paths = {0: a, 1: b}
    # the fish meet at frame 40; in the top view they are one detection for 20 frames
    merged = range(30, 50)
    det = _points_to_detections(stereo_group, paths, {("top", "merge"): merged})
    gt = pd.concat(
        [pd.DataFrame({"frame": t.astype(int), "id": i, "x": P[:, 0], "y": P[:, 1], "z": P[:, 2]})
         for i, P in paths.items()]
    )  # fmt: skip
    linked = link3d(stereo_group, det, n_fish=2, fps=30.0)
    inside = linked[linked["frame"].isin(merged)]
    assert inside.groupby("frame")["id"].nunique().min() == 2  # nobody coasts
    assert inside["shared"].all() and not linked[linked["frame"] < 25]["shared"].any()
    m = evaluate(fuse(stereo_group, det, n_fish=2, fps=30.0), gt, threshold=5.0)
    assert m["num_switches"] == 0 and m["mota"] > 0.97


def test_fish_merged_in_one_view_are_smoothed_around_their_blob(stereo_group):
    # Two fish cross 8 mm apart in y, wobbling in y together; the top view sees one blob
    # for 20 frames. The blob's centre fixes their mean y, the motion their spread.
    t = np.arange(80, dtype=float)
    a = np.stack([-40 + 1.0 * t, 10 * np.sin(t / 4), 560 + 0 * t], axis=1)
    b = np.stack([40 - 1.0 * t, 8.0 + 10 * np.sin(t / 4), 575 + 0 * t], axis=1)
    paths = {0: a, 1: b}
    merged = range(30, 50)
    det = _points_to_detections(stereo_group, paths, {("top", "merge"): merged})
    linked = link3d(stereo_group, det, n_fish=2, fps=30.0)
    # each row carries the pixels it used: the shared detection's are the blob's
    for v in stereo_group.names:
        used = linked[np.isfinite(linked[f"u_{v}"])]
        pixels = set(zip(det[v]["frame"], det[v]["x"], det[v]["y"], strict=True))
        rows = zip(used["frame"], used[f"u_{v}"], used[f"v_{v}"], strict=True)
        assert len(used) > 100 and all(r in pixels for r in rows)
    blob = linked[linked["frame"].isin(merged)]
    assert (blob.groupby("frame")["u_top"].nunique() == 1).all()
    err = {}
    for joint in (True, False):
        res = fuse(stereo_group, det, 2, 30.0, {"smoother": {"joint": joint}})
        inside = res[res["frame"].isin(merged)]
        xyz, f = inside[["x", "y", "z"]].to_numpy(), inside["frame"].to_numpy()
        err[joint] = np.minimum(
            np.linalg.norm(xyz - a[f], axis=1), np.linalg.norm(xyz - b[f], axis=1)
        )
    assert np.median(err[True]) < 2.0 and err[True].max() < 5.0
    assert np.median(err[True]) < 0.6 * np.median(err[False])


def test_a_single_view_ray_comes_only_from_a_detection_no_other_track_explains(stereo_group):
    # Fish b swims past fish a, 40 mm deeper for the top camera, hidden in both views while
    # it passes: a's top detection lies on b's prediction, but it is a's; a ray through it
    # would hold b on a's line of sight. Later the front view alone loses b, and b's own top
    # detection carries it (a ray).
    t = np.arange(80, dtype=float)
    a = np.stack([0.0 * t, 0.0 * t, 560 + 0 * t], axis=1)
    b = np.stack([-40 + 1.0 * t, 0.0 * t, 600 + 0 * t], axis=1)
    paths = {0: a, 1: b}
    hidden, front_lost = range(32, 45), range(58, 66)
    det = _points_to_detections(
        stereo_group, paths, {("top", 1): hidden, ("front", 1): [*hidden, *front_lost]}
    )
    linked = link3d(stereo_group, det, n_fish=2, fps=30.0)
    rays = linked[linked["n_views"] == 1]
    for v in stereo_group.names:
        key = linked[["frame", f"u_{v}", f"v_{v}"]].dropna()
        n = key.groupby(["frame", f"u_{v}", f"v_{v}"])["frame"].transform("size")
        ray_keys = rays[["frame", f"u_{v}", f"v_{v}"]].dropna()
        assert (n.loc[ray_keys.index] == 1).all(), f"a ray through a shared {v} detection"
    assert not rays["frame"].isin(hidden).any()
    assert rays["frame"].isin(front_lost).sum() >= 6  # b's own top detection: a ray
    gt = pd.concat(
        [pd.DataFrame({"frame": t.astype(int), "id": i, "x": P[:, 0], "y": P[:, 1], "z": P[:, 2]})
         for i, P in paths.items()]
    )  # fmt: skip
    m = evaluate(fuse(stereo_group, det, n_fish=2, fps=30.0), gt, threshold=5.0)
    assert m["num_switches"] == 0 and m["mota"] > 0.97


def test_a_shadow_track_leaves_its_neighbour_for_the_untracked_fish(stereo_group):
    t = np.arange(70, dtype=float)
    a = np.stack([0.0 * t, 0.0 * t, 560 + 0 * t], axis=1)  # fish a stays put
    # fish b swims up to a, is hidden (no detection anywhere) from frame 20 to 34 while it
    # turns away, and reappears 30 mm away: its track, left on a, must find it again
    bx = np.where(t < 20, 25 - 1.0 * t, 5 + 2.0 * (t - 20))
    b = np.stack([bx, 0.0 * t + 2.0, 560 + 0 * t], axis=1)
    paths = {0: a, 1: b}
    hidden = range(20, 35)
    det = _points_to_detections(stereo_group, paths, {("top", 1): hidden, ("front", 1): hidden})
    for shadow, ok in ((10.0, True), (0.0, False)):
        linked = link3d(stereo_group, det, n_fish=2, fps=30.0, params={"shadow_mm": shadow})
        late = linked[linked["frame"] >= 45]
        d_b = np.linalg.norm(late[["x", "y", "z"]].to_numpy()[:, None] - b[late["frame"]][:, None],
                             axis=-1).min(axis=1)  # fmt: skip
        found = late.loc[d_b < 3.0, "frame"].nunique() == late["frame"].nunique()
        assert found == ok, f"shadow_mm={shadow}"


def test_merged_in_both_views_the_3d_ids_follow_the_smaller_merge(stereo_group):
    # Two fish side by side (3 mm apart) through frames 40-79, crossing sides inside: the
    # top view holds them in a blob of 2 and keeps their 2D ids; the front view holds them
    # in a blob of 3 (a third fish) and swaps its ids from frame 60 on.
    n = 120
    t = np.arange(n)
    off = np.where(t < 40, 40 - t, np.where(t < 80, 0, t - 80)) * 1.0 + 1.5
    side = np.clip(1.0 - (t - 55) / 5.0, -1.0, 1.0)
    P = np.stack(
        [np.stack([-60 + 1.5 * t, off * s * side, 560.0 + 2 * s * side], 1) for s in (1, -1)]
    )
    gt = pd.DataFrame(
        [
            {"frame": f, "id": i, "x": P[i, f, 0], "y": P[i, f, 1], "z": P[i, f, 2]}
            for i in range(2)
            for f in range(n)
        ]
    )
    merged = (t >= 40) & (t < 80)
    tracks = {}
    for v, blob, swap_from in (("top", 2, n), ("front", 3, 60)):
        px = np.stack([stereo_group[v].project(P[i]) for i in range(2)])
        tracks[v] = pd.DataFrame(
            [
                {
                    "frame": f,
                    "id": 1 - i if f >= swap_from else i,
                    "x": px[i, f, 0],
                    "y": px[i, f, 1],
                    "n_in_blob": blob if merged[f] else 1,
                }
                for f in range(n)
                for i in range(2)
            ]
        )
    for mc in (0.0, 5.0):
        res = fuse(stereo_group, tracks, 2, 30.0, {"merged_continuity": mc})
        m = evaluate(res, gt, threshold=5.0)
        assert m["num_switches"] == 0 and m["idf1"] > 0.99
        # each 3D id keeps one top-view id (the smaller merge's) and takes the front's swap
        assert (res.groupby("id")["id_top"].nunique() == 1).all()
        assert (res.groupby("id")["id_front"].nunique() == 2).all()


def test_pairing_sigma_follows_the_pairing_residuals(stereo_group):
    from zf3d.fuse3d import _View, pairing_sigma, with_defaults

    p = with_defaults({})
    # the residual std of two views is the noise / sqrt(2); never below the 1 px floor
    for noise, lo, hi in ((0.2, 1.0, 1.0), (3.0, 1.8, 2.5), (6.0, 3.6, 5.0)):
        _, tracks = _scene(stereo_group)
        rng = np.random.default_rng(1)
        frames = np.arange(90)
        views = []
        for v in stereo_group.names:
            t = tracks[v].copy()
            t[["x", "y"]] += rng.normal(0.0, noise, (len(t), 2))
            views.append(_View(t, frames))
        s = pairing_sigma(stereo_group, views, {**p, "gate_mm": 20.0})
        assert lo <= s <= hi, (noise, s)


def test_a_ghost_pairing_of_fish_alone_in_their_blobs_is_rejected(stereo_group):
    # Fish 0 shares a blob for frames 20-39 (its prediction grows loose), then the front
    # view loses it for 10 frames, while a false blob sits 16 px beside it there: paired
    # with fish 0's top view, the false blob misses by 7.5 px per view, inside the
    # innovation gate but far off any one fish's pairing.
    n = 90
    t = np.arange(n, dtype=float)
    P = np.stack([np.stack([-40 + 1.0 * t, 0.0 * t + dy, 560.0 + 0 * t], 1) for dy in (0.0, 40.0)])
    lost = (t >= 40) & (t < 50)
    rows = {"top": [], "front": []}
    for v in rows:
        px = np.stack([stereo_group[v].project(P[i]) for i in range(2)])
        for f in range(n):
            for i in range(2):
                if not (v == "front" and i == 0 and lost[f]):
                    nib = 2 if i == 0 and 20 <= f < 40 else 1
                    rows[v].append(
                        {"frame": f, "id": i, "x": px[i, f, 0], "y": px[i, f, 1], "n_in_blob": nib}
                    )
            if v == "front" and lost[f]:
                rows[v].append(
                    {"frame": f, "id": 2, "x": px[0, f, 0] + 16.0, "y": px[0, f, 1], "n_in_blob": 1}
                )
    tracks = {v: pd.DataFrame(r) for v, r in rows.items()}
    for gate, uses_false_blob in ((0.0, True), (3.0, False)):
        linked = link3d(stereo_group, tracks, 2, 30.0, {"pairing_gate": gate})
        there = linked[linked["frame"].between(40, 49)]
        assert (there["id_front"] == 2).any() == uses_false_blob, f"pairing_gate={gate}"
        # the rest of the run is one fish per pairing
        assert linked[linked["frame"] >= 52]["reproj_px"].max() < 0.5
    # without blob counts nobody is known to be alone: no gate
    bare = {v: t.drop(columns="n_in_blob") for v, t in tracks.items()}
    linked = link3d(stereo_group, bare, 2, 30.0, {"pairing_gate": 3.0})
    assert (linked[linked["frame"].between(40, 49)]["id_front"] == 2).any()


def _parallel_pair(group, n_frames=80, lengths=(30.0, 36.0)):
    """Two fish swimming side by side (same velocity), merged in both views over frames
    35-44, in which they change lanes (2 mm either side of the middle, no sideways speed
    before or after). The online linker kept the lanes, so the 3D ids swap fish after the
    merge. The 2D majors are the projected lengths of the bodies (along the motion)."""
    t = np.arange(n_frames, dtype=float)
    direction = np.array([1.0, 0.3, 0.1]) / np.linalg.norm([1.0, 0.3, 0.1])
    side = np.array([-0.3, 1.0, 0.0]) / np.linalg.norm([-0.3, 1.0, 0.0])
    lane = np.cos(np.pi * np.clip((t - 35) / 10, 0, 1))  # 1 -> -1 over the merge
    merge = (t >= 35) & (t < 45)
    rows, rows2d, paths = [], [], []
    for i, L in enumerate(lengths):
        sign = 1.0 if i == 0 else -1.0
        P = np.array([-80.0, -20.0, 560.0]) + 1.5 * t[:, None] * direction
        P = P + (2.0 * sign * lane)[:, None] * side
        paths.append(P)
        ends = [group.project(P + s * 0.5 * L * direction) for s in (1.0, -1.0)]
        major = np.linalg.norm(ends[0] - ends[1], axis=-1)  # (n_cams, n_frames)
        for f in range(n_frames):
            k = 1 - i if f >= 45 else i
            rows.append((f, k, *P[f], 2, 0.5, i, i))
            for c, v in enumerate(group.names):
                rows2d.append((v, f, i, 2 if merge[f] else 1, major[c, f]))
    linked = pd.DataFrame(
        rows, columns=["frame", "id", "x", "y", "z", "n_views", "reproj_px", "id_top", "id_front"]
    )
    t2 = pd.DataFrame(rows2d, columns=["view", "frame", "id", "n_in_blob", "major"])
    return linked, {v: g.drop(columns="view") for v, g in t2.groupby("view")}, paths


@pytest.mark.parametrize("water", [False, True])
def test_body_lengths_from_the_steadiest_view(stereo_group, water):
    from zf3d.fuse3d import body_lengths
    from zf3d.refraction import Interface

    if water:  # a water surface above the fish, a glass front wall before them
        stereo_group = stereo_group.with_interfaces(
            {
                "top": Interface([0, 0, 500], [0, 0, 1], 1.0, 1.333, 0.0),
                "front": Interface([0, 100, 0], [0, 1, 0], 1.0, 1.333, 5.0),
            }
        )
    linked, tracks, _ = _parallel_pair(stereo_group)
    rng = np.random.default_rng(0)
    # the front view's majors wobble (e.g. the tail beat seen side-on): the top view is used
    front = tracks["front"]
    tracks["front"] = front.assign(major=front["major"] * rng.uniform(0.6, 1.4, len(front)))
    lengths, view = body_lengths(stereo_group, linked, tracks)
    assert view == "top"
    nib = linked.merge(
        tracks["top"].rename(columns={"id": "id_top"}), on=["frame", "id_top"], how="left"
    )["n_in_blob"]
    assert np.isnan(lengths[nib.to_numpy() == 2]).all()  # only fish alone in their blobs
    used = np.isfinite(lengths)
    assert used.sum() > 100
    truth = np.where(linked["id_top"] == 0, 30.0, 36.0)
    np.testing.assert_allclose(lengths[used], truth[used], rtol=0.01)
    # no view steady enough: no lengths
    # (fish of one length, two in three of its lengths 15 % too long or too short: inside
    # the band of plausible lengths, too unsteady to use)
    linked_eq, tracks_eq, _ = _parallel_pair(stereo_group, lengths=(33.0, 33.0))
    wobbly = {
        v: t.assign(major=t["major"] * rng.choice([0.85, 1.0, 1.15], len(t)))
        for v, t in tracks_eq.items()
    }
    lengths, view = body_lengths(stereo_group, linked_eq, wobbly)
    assert view is None and np.isnan(lengths).all()
    # a length far from the others (two fish seen as one) is not used
    far = tracks["top"].assign(
        major=tracks["top"]["major"] * np.where(tracks["top"]["frame"] == 60, 1.6, 1.0)
    )
    lengths, view = body_lengths(stereo_group, linked, {**tracks, "top": far})
    assert view == "top" and np.isnan(lengths[linked["frame"].to_numpy() == 60]).all()
    assert np.isfinite(lengths[linked["frame"].to_numpy() == 59]).all()
    # external detections (no 2D identity): nothing to look up
    unlinked = {v: t.assign(id=-1) for v, t in tracks.items()}
    lengths, view = body_lengths(stereo_group, linked, unlinked)
    assert view is None and np.isnan(lengths).all()


def _one_id_at(out: pd.DataFrame, path: np.ndarray, frames) -> bool:
    """The rows of ``out`` nearest (in y) to ``path`` (n_frames, 3) at ``frames`` share one id."""
    ids = []
    for f in frames:
        rows = out[out.frame == f]
        ids.append(int(rows.iloc[np.argmin(np.abs(rows.y - path[f, 1]))]["id"]))
    return len(set(ids)) == 1


def test_relink_tells_parallel_fish_apart_by_their_body_lengths(stereo_group):
    from zf3d.fuse3d import relink

    linked, tracks, paths = _parallel_pair(stereo_group)

    def same_fish_early_and_late(out):
        return _one_id_at(out, paths[0], (10, 70))

    # the motion cannot tell the two continuations apart: the linker's swap stands
    assert not same_fish_early_and_late(relink(linked, tracks))
    # the body lengths can
    assert same_fish_early_and_late(relink(linked, tracks, cameras=stereo_group))
    # equal lengths: back to the motion alone
    linked_eq, tracks_eq, _ = _parallel_pair(stereo_group, lengths=(33.0, 33.0))
    assert not same_fish_early_and_late(relink(linked_eq, tracks_eq, cameras=stereo_group))
    # a merge of more fish than the stitch's max_group in every view (a shoal): the
    # motion leaves the linker's identities as they are, the lengths still decide
    shoal = {v: t.assign(n_in_blob=t["n_in_blob"].replace(2, 5)) for v, t in tracks.items()}
    out = relink(linked, shoal, cameras=stereo_group)
    assert same_fish_early_and_late(out)
    kept = relink(linked, shoal)
    by = ["frame", "id"]
    pd.testing.assert_frame_equal(
        kept.sort_values(by).reset_index(drop=True), linked.sort_values(by).reset_index(drop=True)
    )


def test_relink_does_not_cut_an_interaction_at_a_run_without_lengths(stereo_group):
    from zf3d.fuse3d import relink

    linked, tracks, paths = _parallel_pair(stereo_group)
    rng = np.random.default_rng(1)
    # lengths from the top view only (the front view's wobble); in frames 36-43 of the
    # merge the front view sees the two fish apart for a moment: a run alone without a
    # length, in the middle of the lane change
    front = tracks["front"]
    front = front.assign(major=front["major"] * rng.uniform(0.6, 1.4, len(front)))
    front.loc[front["frame"].between(36, 43), "n_in_blob"] = 1
    tracks = {**tracks, "front": front}
    out = relink(linked, tracks, cameras=stereo_group)
    # the lengths before and after the merge still decide
    assert _one_id_at(out, paths[0], (10, 70))


def test_runs_without_finds_the_runs_that_have_none():
    from zf3d.fuse3d import _runs_without

    linked = pd.DataFrame({"frame": np.r_[0:8, 0:8], "id": np.r_[[0] * 8, [3] * 8]})
    flag = np.r_[[1, 1, 0, 1, 1, 1, 0, 1], [1, 1, 1, 1, 0, 0, 1, 1]].astype(bool)
    has = np.r_[[0, 1, 0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 1, 0, 1, 0]].astype(bool)
    out = _runs_without(linked, flag, has)
    # id 0: runs 0-1 (has 1), 3-5 (none), 7 (none); id 3: runs 0-3 (none), 6-7 (has 6)
    assert np.flatnonzero(out).tolist() == [3, 4, 5, 7, 8, 9, 10, 11]
    shuffled = linked.sample(frac=1.0, random_state=0)
    back = _runs_without(shuffled, flag[shuffled.index], has[shuffled.index])
    np.testing.assert_array_equal(back[np.argsort(shuffled.index)], out)
    # a run ends where the id changes (id 1 ends at frame 2, id 2 starts at frame 3) and
    # where a frame is missing (id 2 skips frame 5)
    linked = pd.DataFrame({"frame": [0, 1, 2, 3, 4, 6, 7], "id": [1, 1, 1, 2, 2, 2, 2]})
    flag = np.ones(7, bool)
    has = np.array([0, 1, 0, 0, 0, 0, 1], bool)
    assert np.flatnonzero(_runs_without(linked, flag, has)).tolist() == [3, 4]


def test_trim_runs_drops_the_ends_of_each_ids_runs():
    from zf3d.fuse3d import _trim_runs

    frames = np.r_[0:10, 0:10]
    ids = np.r_[[0] * 10, [7] * 10]
    flag = np.r_[[1, 1, 1, 1, 1, 1, 0, 1, 1, 1], [0, 1, 1, 1, 1, 1, 1, 1, 1, 0]].astype(bool)
    linked = pd.DataFrame({"frame": frames, "id": ids})
    one = _trim_runs(linked, flag, 1)
    # id 0: runs 0-5 and 7-9 -> 1-4 and 8; id 7: run 1-8 -> 2-7 (the ids do not mix)
    assert np.flatnonzero(one[:10]).tolist() == [1, 2, 3, 4, 8]
    assert np.flatnonzero(one[10:]).tolist() == [2, 3, 4, 5, 6, 7]
    assert not _trim_runs(linked, flag, 5).any()
    shuffled = linked.sample(frac=1.0, random_state=0)
    back = _trim_runs(shuffled, flag[shuffled.index], 1)
    np.testing.assert_array_equal(back[np.argsort(shuffled.index)], one)


def test_relink_gives_no_bonus_to_the_linkers_own_links_without_2d_identities():
    from zf3d.fuse3d import relink

    # Two fish swim side by side 20 mm apart (jittered like Kalman-filtered points) through
    # a 21-frame interaction, after which the online linker swapped them. The motion on
    # both sides favours undoing the swap, but by less than the stitch's bonus for the
    # linker's own links (pf_bonus, 1 nat each).
    rng = np.random.default_rng(0)
    t = np.arange(80, dtype=float)
    paths = [
        np.stack([2.0 * t, np.full_like(t, y0), np.full_like(t, 600.0)], axis=1)
        + rng.normal(0.0, 0.3, (t.size, 3))
        for y0 in (10.0, -10.0)
    ]
    inter = (t >= 30) & (t <= 50)
    rows, rows2d = [], []
    for f in range(t.size):
        for i, p in enumerate(paths):
            k = 1 - i if f > 50 else i
            rows.append((f, k, *p[f], 2, 0.5, i, i, bool(inter[f])))
            for v in ("top", "front"):
                rows2d.append((v, f, i, 2 if inter[f] else 1))
    cols = ["frame", "id", "x", "y", "z", "n_views", "reproj_px", "id_top", "id_front", "shared"]
    linked = pd.DataFrame(rows, columns=cols)
    t2 = pd.DataFrame(rows2d, columns=["view", "frame", "id", "n_in_blob"])
    tracks = {v: g.drop(columns="view") for v, g in t2.groupby("view")}

    def same_fish_before_and_after(out):
        return _one_id_at(out, paths[0], (10, 70))

    # with 2D identities the linker followed them through the interaction: its links stand
    assert not same_fish_before_and_after(relink(linked, tracks))
    # external detections: the linker's links through the interaction are no evidence,
    # and the motion undoes the swap
    unlinked = {v: g.assign(id=-1) for v, g in tracks.items()}
    assert same_fish_before_and_after(relink(linked, unlinked, near_mm=10.0))


def _crossing_in_top_view(group, spread_mm: float, swapped: bool, seed: int = 0):
    """Two fish 60 mm apart in depth pass each other in the top image at frame 40; after
    it they drift apart in x by ``spread_mm`` per frame. Returns the truth (2, n, 3), the 2D
    tracks (front ids always right; top ids exchanged from frame 40 if ``swapped``) and the
    linked table link3d makes when it carries the top view's 2D ids through."""
    from zf3d.fuse3d import weighted_points

    rng = np.random.default_rng(seed)
    n = 100
    t = np.arange(n, dtype=float)
    after = np.maximum(t - 40, 0)
    P = np.stack(
        [
            np.stack([spread_mm / 2 * after, -40 + t, 540 + 0 * t], 1),
            np.stack([-spread_mm / 2 * after, 40 - t, 600 + 0 * t], 1),
        ]
    )
    rows = {"top": [], "front": []}
    px = {v: np.stack([group[v].project(P[i]) for i in range(2)]) for v in rows}
    for v in rows:
        px[v] += rng.normal(0, 0.3, px[v].shape)
        for f in range(n):
            for i in range(2):
                tid = 1 - i if (v == "top" and swapped and f >= 40) else i
                nib = 2 if (v == "top" and 34 <= f < 46) else 1
                rows[v].append(
                    {
                        "frame": f,
                        "id": tid,
                        "x": px[v][i, f, 0],
                        "y": px[v][i, f, 1],
                        "n_in_blob": nib,
                    }
                )
    tracks = {v: pd.DataFrame(r) for v, r in rows.items()}
    # link3d's table: track k pairs front id k with top id k in every frame
    out = []
    for k in range(2):
        pix = np.stack(
            [
                tracks[v][tracks[v]["id"] == k].sort_values("frame")[["x", "y"]].to_numpy()
                for v in ("top", "front")
            ]
        )
        mer = np.stack(
            [
                tracks[v][tracks[v]["id"] == k].sort_values("frame")["n_in_blob"].to_numpy() > 1
                for v in ("top", "front")
            ]
        )
        pts, cov, rep = weighted_points(
            group, pix, mer, {"sigma_isolated_px": 1.0, "sigma_merged_px": 8.0}
        )
        df = pd.DataFrame(
            {"frame": np.arange(n), "id": k, "x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
        )
        df = df.assign(**covariance_columns(cov))
        df = df.assign(
            n_views=2, reproj_px=np.nanmean(rep, axis=0), shared=False, id_top=k, id_front=k
        )
        out.append(df)
    return P, tracks, pd.concat(out, ignore_index=True)


@pytest.mark.parametrize(
    ("spread_mm", "swapped", "swaps"),
    [(0.5, True, 1), (0.0, True, 0), (0.5, False, 0)],
    ids=["ghost-after-the-crossing", "no-evidence", "right-already"],
)
def test_repair_swaps_back_a_2d_swap_carried_into_the_pairings(
    stereo_group, spread_mm, swapped, swaps
):
    from zf3d.fuse3d import repair_pairings, with_defaults

    P, tracks, linked = _crossing_in_top_view(stereo_group, spread_mm, swapped)
    out, n = repair_pairings(stereo_group, linked, tracks, with_defaults({}))
    assert n == swaps
    late = out[out["frame"] >= 50].sort_values(["id", "frame"])
    for k in range(2):  # each track (front id k) ends on fish k, in 3D, whatever the top ids
        xyz = late[late["id"] == k][["x", "y", "z"]].to_numpy()
        err = np.linalg.norm(xyz - P[k, 50:], axis=1)
        if spread_mm > 0:
            assert np.median(err) < 1.0, f"track {k}: {np.median(err):.1f} mm"
    if swaps:
        assert (late[late["id"] == 0]["id_top"] == 1).all()
    else:
        pd.testing.assert_frame_equal(out, linked)
    off, n = repair_pairings(stereo_group, linked, tracks, with_defaults({"repair_px": 0}))
    assert n == 0 and off is linked

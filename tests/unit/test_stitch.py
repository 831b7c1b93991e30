"""Tests of zf3d.stitch: tracklets, link costs and relinking across a merge."""

import numpy as np
import pandas as pd
import pytest

from zf3d.errors import Zf3dError
from zf3d.stitch import (
    confident,
    params_with_defaults,
    stitch,
    tracklet_labels,
    undo_flickers,
)

MERGE = range(12, 19)  # frames in which the two fish share one blob


def _crossing(swap: bool) -> tuple[pd.DataFrame, np.ndarray]:
    """Two fish crossing at an angle; the filter's ids optionally swapped after the merge.

    Returns the track table and the true positions, shape (frames, 2, 2).
    """
    t = np.arange(31, dtype=float)
    a = np.stack([10 + 3.0 * t, 50 + 1.0 * t], axis=1)
    b = np.stack([100 - 3.0 * t, 50 + 1.0 * t + 0.2 * (t - 15)], axis=1)
    truth = np.stack([a, b], axis=1)
    rows = []
    for f in range(t.size):
        merged = f in MERGE
        for i in range(2):
            pid = 1 - i if swap and f > MERGE[-1] else i
            x, y = truth[f, i]
            if merged:  # the filter's estimate inside a merge is rough
                x, y = truth[f].mean(axis=0) + (i - 0.5) * np.array([2.0, 0.0])
                pid = 1 - i if swap else i
            rows.append((f, pid, x, y, 20.0, 5.0, 0.0, 2 if merged else 1, False))
    cols = ["frame", "id", "x", "y", "major", "minor", "angle", "n_in_blob", "coasting"]
    return pd.DataFrame(rows, columns=cols), truth


def _id_at(df, f, xy):
    g = df[df.frame == f]
    return int(g.iloc[np.argmin(np.hypot(g.x - xy[0], g.y - xy[1]))]["id"])


def test_tracklet_labels_split_at_merges():
    df, _ = _crossing(False)
    lab = tracklet_labels(df)
    assert (lab[df["n_in_blob"].to_numpy() == 2] == -1).all()
    assert len(np.unique(lab[lab >= 0])) == 4  # two fish, before and after the merge


def test_a_lone_blob_next_to_a_lost_fish_is_not_confident(monkeypatch):
    # Frames 1-3: fish 0 has a blob to itself while fish 1 coasts half a body length away
    # (most likely hidden in that blob); fish 2 is alone far from both. Frames 0 and 4: no
    # one lost.
    cols = ["frame", "id", "x", "y", "major", "n_in_blob", "coasting"]
    lost = (1, 2, 3)
    rows = [(f, 0, 100.0 + f, 100.0, 30.0, 1, False) for f in range(5)]
    rows += [(f, 1, 115.0 + f, 100.0, 30.0, 1, f in lost) for f in range(5)]
    rows += [(f, 2, 400.0, 300.0, 30.0, 1, False) for f in range(5)]
    df = pd.DataFrame(rows, columns=cols)
    expected = ~df["frame"].isin(lost).to_numpy() | df["id"].eq(2).to_numpy()
    np.testing.assert_array_equal(confident(df), expected)
    # the lost fish's neighbour is cut out of its run: fish 0 has two tracklets
    lab = tracklet_labels(df)
    assert len(np.unique(lab[(df["id"] == 0).to_numpy()])) == 3  # -1, before, after
    # blocks of frames that split the lost stretch, a shuffled index, frames that are
    # negative and not whole: the same rows
    monkeypatch.setattr("zf3d.stitch.LOST_BLOCK_FRAMES", 2)
    np.testing.assert_array_equal(confident(df), expected)
    perm = np.random.default_rng(0).permutation(len(df))
    shuffled = df.iloc[perm].set_index(pd.Index(perm * 7 + 3))
    np.testing.assert_array_equal(confident(shuffled), expected[perm])
    np.testing.assert_array_equal(confident(df.assign(frame=df["frame"] - 2.5)), expected)
    # a lost fish more than a body length away changes nothing
    far = df.assign(x=np.where(df["id"] == 1, df["x"] + 40.0, df["x"]))
    np.testing.assert_array_equal(confident(far), ~far["coasting"].to_numpy())
    # without body lengths (e.g. 3D tables) the rule is n_in_blob == 1 and not coasting
    np.testing.assert_array_equal(confident(df.drop(columns="major")), ~df["coasting"].to_numpy())


def test_a_one_frame_exchange_of_two_fish_is_undone():
    # Two fish swim side by side 30 px apart; in frame 10 the filter gives each the other's
    # blob, and in frame 11 it gives them back.
    cols = ["frame", "id", "x", "y", "major", "n_in_blob", "coasting"]
    t = np.arange(21, dtype=float)
    rows = [(f, i, 3.0 * f, 100.0 + 30.0 * i, 30.0, 1, False) for f in t for i in (0, 1)]
    df = pd.DataFrame(rows, columns=cols)
    flicked = df.assign(id=np.where(df["frame"] == 10, 1 - df["id"], df["id"]))
    out, n = undo_flickers(flicked, sigma_a=0.5)
    assert n == 1
    pd.testing.assert_frame_equal(out, df)
    # the stitch does it first: the tracks come out whole
    st = stitch(flicked)
    assert (st.groupby("id")["y"].nunique() == 1).all()
    # one fish's abrupt move alone is no exchange, nor are the rough rows of a merge
    turn = df.assign(y=np.where((df["id"] == 0) & (df["frame"] >= 10), 115.0, df["y"]))
    assert undo_flickers(turn, sigma_a=0.5)[1] == 0
    merged = flicked.assign(n_in_blob=np.where(flicked["frame"] == 10, 2, 1))
    assert undo_flickers(merged, sigma_a=0.5)[1] == 0


def test_stitch_undoes_a_swap_at_separation():
    df, truth = _crossing(swap=True)
    assert _id_at(df, 5, truth[5, 0]) != _id_at(df, 25, truth[25, 0])  # the filter's swap
    out = stitch(df)
    for i in range(2):
        assert _id_at(out, 5, truth[5, i]) == _id_at(out, 25, truth[25, i])
    assert len(out) == len(df)
    assert (out.groupby("frame")["id"].apply(sorted).map(tuple) == (0, 1)).all()
    # rows inside the merge follow the interpolation of their chain
    assert _id_at(out, 13, truth[13, 0]) == _id_at(out, 5, truth[5, 0])


def test_a_gap_row_far_from_every_interpolation_is_dropped_when_rows_may_be_missing():
    df, truth = _crossing(swap=True)
    # in frame 15 of the merge one row lies 60 px off both fish (e.g. a ghost point)
    far = (df.frame == 15) & (df.id == 0)
    df.loc[far, "x"] += 60.0
    kept = stitch(df, complete=False)  # no limit: some chain takes it
    assert len(kept) == len(df)
    out = stitch(df, complete=False, max_gap_distance=20.0)
    assert len(out) == len(df) - 1
    assert not ((out.frame == 15) & np.isclose(out.x, df.loc[far, "x"].iloc[0])).any()
    for i in range(2):  # the links are the same
        assert _id_at(out, 5, truth[5, i]) == _id_at(out, 25, truth[25, i])
    # a complete table (2D tracks) keeps every row: the limit does not apply
    assert len(stitch(df, max_gap_distance=20.0)) == len(df)


def test_stitch_keeps_a_right_decision_and_can_be_disabled():
    df, _ = _crossing(swap=False)
    out = stitch(df)
    merged = df.sort_values(["frame", "id"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(out[out.n_in_blob == 1], merged[merged.n_in_blob == 1])
    swapped, _ = _crossing(swap=True)
    same = stitch(swapped, {"enabled": False})
    assert (same["id"].to_numpy() == swapped.sort_values(["frame", "id"])["id"].to_numpy()).all()


def test_after_a_merge_of_more_than_max_group_fish_the_filters_links_stand():
    from zf3d.stitch import gap_group

    df, truth = _crossing(swap=True)
    df["n_in_blob"] = np.where(df["n_in_blob"] == 2, 4, 1)  # as if two more fish were in it
    lab = tracklet_labels(df)
    groups = gap_group(df, lab)
    assert sorted(groups.tolist()) == [0, 0, 4, 4]  # the gap after each fish's first tracklet
    kept = stitch(df)  # max_group 3: a blob of 4 is a shoal, the filter's swap stands
    assert _id_at(kept, 5, truth[5, 0]) != _id_at(kept, 25, truth[25, 0])
    for limit in (0, 4):  # no limit, or one the merge is within: the motion undoes the swap
        out = stitch(df, {"max_group": limit})
        for i in range(2):
            assert _id_at(out, 5, truth[5, i]) == _id_at(out, 25, truth[25, i])


def test_no_bonus_for_the_filters_own_link_across_a_guessed_gap():
    from zf3d.stitch import gap_group

    df, truth = _crossing(swap=True)
    lab = tracklet_labels(df)
    in_gap = (lab < 0).astype(np.int64)
    assert sorted(gap_group(df, lab, in_gap).tolist()) == [0, 0, 1, 1]
    big = {"pf_bonus": 1e3}  # the filter's own links win over any motion
    kept = stitch(df, big)
    assert _id_at(kept, 5, truth[5, 0]) != _id_at(kept, 25, truth[25, 0])
    # its ids were guesses inside the merge: no bonus there, the motion undoes the swap
    out = stitch(df.assign(id_guessed=lab < 0), big)
    for i in range(2):
        assert _id_at(out, 5, truth[5, i]) == _id_at(out, 25, truth[25, i])
    # a guess outside the gaps (the first frame) leaves the bonus
    kept = stitch(df.assign(id_guessed=df["frame"].to_numpy() == 0), big)
    assert _id_at(kept, 5, truth[5, 0]) != _id_at(kept, 25, truth[25, 0])
    assert "id_guessed" in out  # (the column is the caller's: it stays)


def test_a_velocity_from_one_step_is_trusted_less_than_one_from_three():
    from zf3d.stitch import VELOCITY_FRAMES, velocity_sigma

    sv = velocity_sigma(np.array([1, 2, 3, 4, 10]), 0.5, 6.0)
    assert sv[0] == 6.0  # one frame: no velocity, the typical speed
    assert sv[1] > sv[2] > sv[3] == sv[4] > 0.5  # steps 1, 2, 3 (VELOCITY_FRAMES - 1), 3
    assert VELOCITY_FRAMES == 4
    # one step between two positions with 1 px noise: sqrt(2) px/frame, plus the drift
    assert sv[1] == pytest.approx(np.sqrt(0.5**2 + 2.0))


def test_stitch_params():
    assert params_with_defaults(None)["enabled"] is True
    with pytest.raises(Zf3dError, match="max_gap_frames"):
        params_with_defaults({"max_gap_frames": 0})
    with pytest.raises(Zf3dError, match="unknown"):
        params_with_defaults({"gap": 3})
    for bad in (-1, 2.5, True, "3"):
        with pytest.raises(Zf3dError, match="max_group"):
            params_with_defaults({"max_group": bad})


def test_join_chunks_matches_ids_in_the_overlap():
    from zf3d.stitch import join_chunks

    df, truth = _crossing(swap=False)
    a = df[df.frame <= 22]
    b = df[df.frame >= 20].assign(id=lambda d: 1 - d["id"])  # the next chunk's own ids
    out = join_chunks([a, b])
    assert len(out) == len(df) and out["frame"].nunique() == df["frame"].nunique()
    for i in range(2):
        assert _id_at(out, 5, truth[5, i]) == _id_at(out, 28, truth[28, i])
    with pytest.raises(Zf3dError, match="share no frame"):
        join_chunks([df[df.frame < 10], df[df.frame > 20]])


def test_join_chunks_cuts_at_the_latest_frame_where_the_chunks_agree(caplog):
    from zf3d.stitch import join_chunks

    df, _ = _crossing(swap=False)
    a = df[df.frame <= 25]
    # the next chunk started afresh: off at first, the same as the previous one from frame
    # 18 (its filter converged); its frames after the overlap are its own
    b = df[df.frame >= 12].copy()
    early = b.frame < 18
    b.loc[early, "x"] += 3.0
    b.loc[b.frame > 25, "y"] += 0.5  # marks rows that can only come from chunk b
    b["id"] = 1 - b["id"]
    with caplog.at_level("INFO", logger="zf3d.stitch"):
        out = join_chunks([a, b])
    assert "agrees with chunk 0 on 8 of 14 shared frames (the last 8); joined at frame 25" in (
        caplog.text
    )
    # frames before 25 from chunk a, from 25 on from chunk b (with a's ids)
    key = ["frame", "id"]
    ref = pd.concat([a[a.frame < 25], b[b.frame >= 25].assign(id=lambda d: 1 - d["id"])])
    pd.testing.assert_frame_equal(
        out.sort_values(key).reset_index(drop=True)[key + ["x", "y"]],
        ref.sort_values(key).reset_index(drop=True)[key + ["x", "y"]],
    )
    # chunks that never agree: joined at a confident frame, with a warning
    b_off = b.assign(x=b["x"] + 3.0)
    with caplog.at_level("WARNING", logger="zf3d.stitch"):
        join_chunks([a, b_off])
    assert "never agree in their 14 shared frames" in caplog.text


def test_identity_decisions_score_the_kept_continuation():
    from zf3d.stitch import identity_decisions

    right, _ = _crossing(swap=False)
    wrong, _ = _crossing(swap=True)
    d_right, d_wrong = identity_decisions(right), identity_decisions(wrong)
    assert list(d_right.columns) == [
        "frame",
        "id",
        "gap_frames",
        "cost",
        "best_other",
        "margin",
        "n_alternatives",
    ]
    assert len(d_right) == len(d_wrong) == 2  # one separation per fish
    assert (d_right["frame"] == MERGE[-1] + 1).all()
    assert (d_right["gap_frames"] == len(MERGE) + 1).all()
    assert (d_right["n_alternatives"] == 1).all()
    # the motion backs the right identities and contradicts the swapped ones, by as much
    assert (d_right["margin"] > 5).all()
    np.testing.assert_allclose(np.sort(d_wrong["margin"]), np.sort(-d_right["margin"]), atol=1e-6)


def test_length_noise_weighs_the_length_difference_by_the_tracklets_lengths_robustly():
    from zf3d.stitch import LENGTH_HUBER, link_costs

    def table(ids, t0, t1, major, n_major, offset):
        k = len(ids)
        cols = {"id": ids, "t0": t0, "t1": t1, "major": major, "n": 20, "n_major": n_major}
        cols.update({c: np.zeros(k) for c in ("x0", "y0", "x1", "y1", "vx0", "vy0", "vx1", "vy1")})
        return pd.DataFrame(cols, index=np.arange(k) * 2 + offset)

    ends = table([0, 1, 2], [0, 0, 0], [10, 10, 10], [30.0, 30.0, 30.0], [2, 40, 40], 0)
    # one start per end, the same motion everywhere: the costs differ by the lengths only
    starts = table([5, 6, 7], [20, 20, 20], [30, 30, 30], [31.0, 31.0, 45.0], [2, 40, 40], 1)
    stats = {"sigma_a": 0.3, "speed": 1.0, "max_step": 5.0, "sigma_major": 1.0}
    s_med, s_frame = 0.3, 1.0
    c = link_costs(ends, starts, stats, 50, 0.0, length_noise=(s_med, s_frame)).toarray()
    # the same 1 mm difference says more between long tracklets (2 vs 40 lengths each)
    assert c[1, 1] > c[0, 0]
    sig = np.sqrt(2 * s_med**2 + s_frame**2 * (2 / 40))
    # beyond LENGTH_HUBER sigma the cost grows linearly: a tracklet far off (two fish seen
    # as one) cannot outweigh everything else
    z1, z2 = 1.0 / sig, 15.0 / sig
    assert z2 > z1 > LENGTH_HUBER
    assert c[1, 2] - c[1, 1] == pytest.approx(LENGTH_HUBER * (z2 - z1))
    with pytest.raises(Zf3dError, match="length_noise"):
        link_costs(ends, starts, stats, 50, 0.0, length_noise=(0.0, 1.0))
    # without the model: the 2D tracks' quadratic term
    q = link_costs(ends, starts, stats, 50, 0.0).toarray()
    assert q[1, 2] - q[1, 1] == pytest.approx(0.25 * (15.0**2 - 1.0**2))

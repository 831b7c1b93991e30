"""Identities checked by body lengths (zf3d.reconcile): forward against backward runs, and at
every contact; the label store."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from zf3d.io.labels import LabelStore
from zf3d.reconcile import (
    check_contacts,
    contacts,
    disputes,
    exchange,
    partner_changes,
    reconcile,
)

FPS = 30.0
N = 300  # frames
MEET = 150  # the two fish touch here


def _two_fish():
    """Fish 0 (30 mm long) and fish 1 (36 mm) swim towards each other along x, touch at
    frame MEET (1 mm apart in y) and swim on: (N, 2, 3) mm."""
    t = np.arange(N, dtype=float)
    x0 = 1.0 * (t - MEET)
    pos = np.zeros((N, 2, 3))
    pos[:, 0, 0], pos[:, 1, 0] = x0, -x0
    pos[:, 0, 1], pos[:, 1, 1] = 0.5, -0.5
    pos[:, :, 2] = 100.0
    return pos


def _table(pos, swap_at=None, ids=(0, 1)):
    """Track rows of ``pos``; the tracks exchange their fish from ``swap_at`` on."""
    rows = []
    for f in range(len(pos)):
        for k, i in enumerate(ids):
            fish = 1 - k if swap_at is not None and f >= swap_at else k
            rows.append((f, i, *pos[f, fish]))
    return pd.DataFrame(rows, columns=["frame", "id", "x", "y", "z"])


def _lengths(table, pos, true_lengths, noise=0.2, seed=0):
    """Each row's body length: the length of the fish nearest to it, plus noise."""
    rng = np.random.default_rng(seed)
    X = table[["x", "y", "z"]].to_numpy()
    at = pos[table["frame"].to_numpy()]
    nearest = np.argmin(np.linalg.norm(at - X[:, None], axis=-1), axis=1)
    return np.asarray(true_lengths)[nearest] + rng.normal(0, noise, len(table))


def _fish_of(table, pos):
    """Per (frame, id) the fish the row lies on."""
    X = table[["x", "y", "z"]].to_numpy()
    at = pos[table["frame"].to_numpy()]
    return np.argmin(np.linalg.norm(at - X[:, None], axis=-1), axis=1)


def test_an_exchange_the_forward_run_made_is_undone_where_the_lengths_differ():
    pos = _two_fish()
    forward = _table(pos, swap_at=MEET + 1)  # exchanged at the contact
    backward = _table(pos, ids=(7, 3))  # right, with ids of its own
    changes = partner_changes(forward, backward)
    assert [c[1:] for c in changes] == [(0, 7, 3), (1, 3, 7)]
    assert all(abs(c[0] - (MEET + 1)) <= 1 for c in changes)
    (d,) = disputes(changes, span=60)
    assert exchange(d) == {0: 1, 1: 0}
    out, info = reconcile(forward, backward, _lengths(forward, pos, [30.0, 36.0]), FPS)
    assert info == {"disputes": 1, "exchanged": 1}
    fish = _fish_of(out, pos)
    for i in (0, 1):  # each output id stays on one fish the whole time
        assert len(set(fish[out["id"].to_numpy() == i])) == 1
    pd.testing.assert_frame_equal(out[["frame", "x", "y", "z"]], forward[["frame", "x", "y", "z"]])


def test_the_forward_run_stands_where_the_backward_run_exchanged_them():
    pos = _two_fish()
    forward = _table(pos)
    backward = _table(pos, swap_at=MEET - 1, ids=(7, 3))
    out, info = reconcile(forward, backward, _lengths(forward, pos, [30.0, 36.0]), FPS)
    assert info == {"disputes": 1, "exchanged": 0}
    pd.testing.assert_frame_equal(out, forward)


def test_without_a_clear_length_difference_the_forward_run_stands():
    pos = _two_fish()
    forward = _table(pos, swap_at=MEET + 1)
    backward = _table(pos, ids=(7, 3))
    for lengths in (
        _lengths(forward, pos, [33.0, 33.4]),  # within the margin
        np.full(len(forward), np.nan),  # no lengths at all
    ):
        out, info = reconcile(forward, backward, lengths, FPS)
        assert info == {"disputes": 1, "exchanged": 0}
        pd.testing.assert_frame_equal(out, forward)


def test_runs_that_agree_have_no_dispute_and_a_track_that_restarts_is_marked():
    pos = _two_fish()
    forward = _table(pos).assign(restart=False)
    out, info = reconcile(forward, _table(pos, ids=(5, 4)), np.full(len(forward), 33.0), FPS)
    assert info == {"disputes": 0, "exchanged": 0}
    pd.testing.assert_frame_equal(out, forward)
    # an undone exchange starts a new smoother segment where the tracks meet
    swapped = _table(pos, swap_at=MEET + 1).assign(restart=False)
    out, _ = reconcile(swapped, _table(pos), _lengths(swapped, pos, [30.0, 36.0]), FPS)
    marked = out[out["restart"]]
    assert sorted(marked["id"]) == [0, 1]
    assert (abs(marked["frame"] - MEET) <= 1).all()


def test_an_open_change_is_no_dispute():
    # track 0 moves to a partner nobody gives up (the backward run lost a fish)
    assert exchange([(10, 0, 5, 6)]) is None
    assert disputes([(10, 0, 5, 6)], span=60) == []
    # a three-way exchange closes
    d = [(10, 0, 5, 6), (11, 1, 6, 7), (12, 2, 7, 5)]
    assert exchange(d) == {0: 2, 1: 0, 2: 1}
    assert disputes(d, span=60) == [d]
    with pytest.raises(ValueError, match="3 lengths for 600 track rows"):
        reconcile(_table(_two_fish()), _table(_two_fish()), np.zeros(3), FPS)


def _three_meetings():
    """Two fish swim side by side along x and touch (1 mm apart) at frames 50, 150 and 250,
    30 mm apart in y between: (N, 2, 3) mm."""
    t = np.arange(N, dtype=float)
    pos = np.zeros((N, 2, 3))
    pos[:, :, 0] = t[:, None]
    pos[:, 1, 1] = 1.0 + 30.0 * np.abs(np.sin(np.pi * (t - 50.0) / 100.0))
    pos[:, :, 2] = 100.0
    return pos


def test_the_contacts_of_two_tracks_are_found_and_joined():
    pos = _three_meetings()
    found = contacts(_table(pos))
    assert [(a, b) for _, _, a, b in found] == [(0, 1)] * 3
    for (t0, t1, _, _), meet in zip(found, (50, 150, 250), strict=True):
        assert t0 <= meet <= t1 and t1 - t0 < 25
    # runs of one pair within the join are one contact; missing rows are no contact
    assert len(contacts(_table(pos), join=100)) == 1
    gone = _table(pos)
    gone.loc[gone["frame"].between(140, 160) & (gone["id"] == 1), ["x", "y", "z"]] = np.nan
    assert len(contacts(gone)) == 2


def test_an_exchange_at_a_contact_is_undone_where_the_lengths_show_it():
    pos = _two_fish()
    swapped = _table(pos, swap_at=MEET + 1).assign(restart=False)
    out, info = check_contacts(swapped, _lengths(swapped, pos, [30.0, 36.0]), FPS)
    assert info == {"contacts": 1, "exchanged": 1}
    fish = _fish_of(out, pos)
    for i in (0, 1):
        assert len(set(fish[out["id"].to_numpy() == i])) == 1
    pd.testing.assert_frame_equal(out[["frame", "x", "y", "z"]], swapped[["frame", "x", "y", "z"]])
    marked = out[out["restart"]]
    assert sorted(marked["id"]) == [0, 1] and (abs(marked["frame"] - MEET) <= 1).all()
    assert check_contacts(out, _lengths(out, pos, [30.0, 36.0]), FPS)[1]["exchanged"] == 0
    # tracks that kept their fish, lengths too close to tell, no lengths: nothing changes
    kept = _table(pos)
    for table, lengths in (
        (kept, _lengths(kept, pos, [30.0, 36.0])),
        (swapped, _lengths(swapped, pos, [33.0, 33.4])),
        (swapped, np.full(len(swapped), np.nan)),
    ):
        out, info = check_contacts(table, lengths, FPS)
        assert info == {"contacts": 1, "exchanged": 0}
        pd.testing.assert_frame_equal(out, table)


def test_of_several_contacts_of_a_pair_the_one_where_the_lengths_change_is_undone():
    pos = _three_meetings()
    swapped = _table(pos, swap_at=151)  # exchanged at the second contact only
    lengths = _lengths(swapped, pos, [30.0, 34.0])
    out, info = check_contacts(swapped, lengths, FPS)
    assert info == {"contacts": 3, "exchanged": 1}
    fish = _fish_of(out, pos)
    for i in (0, 1):
        assert len(set(fish[out["id"].to_numpy() == i])) == 1
    # the windows stop at the pair's other contacts: with 4 s windows of 300 frames the
    # first and last contacts still see no change of lengths
    assert check_contacts(swapped, lengths, FPS * 2.5)[1]["exchanged"] == 1
    with pytest.raises(ValueError, match="2 lengths for 600 track rows"):
        check_contacts(swapped, np.zeros(2), FPS)


def test_the_label_store_gives_the_frames_in_order_and_back_last_first():
    rng = np.random.default_rng(0)
    # one view with few labels (kept as bytes), one with more than 255
    frames = [
        [rng.integers(0, 12, (5, 7), dtype=np.int32), rng.integers(0, 300, (4, 6), dtype=np.int32)]
        for _ in range(4)
    ]
    with LabelStore() as store:
        store.fill(iter(frames))
        ahead = list(store.forward())  # read while the thread fills
        assert store.wait() == len(store) == 4
        back = list(store.reverse())
    for got, want in [*zip(ahead, frames, strict=True), *zip(back, frames[::-1], strict=True)]:
        for g, w in zip(got, want, strict=True):
            assert g.dtype == np.int32
            np.testing.assert_array_equal(g, w)


def test_the_label_store_hands_a_detection_error_to_its_readers():
    def frames():
        yield [np.zeros((3, 3), np.int32)]
        raise OSError("video.mp4: cannot decode frame 1")

    with LabelStore() as store:
        store.fill(frames())
        with pytest.raises(OSError, match="cannot decode frame 1"):
            list(store.forward())
        with pytest.raises(OSError, match="cannot decode frame 1"):
            list(store.reverse())

"""Identity exchanges undone by body lengths: where two runs disagree, and at every contact.

A causal filter decides every contact of two fish from the motion before it. Run backward
in time, the same filter decides from the motion after it, and it errs at other contacts:
on the synthetic stereo sets the two runs share few of their identity exchanges
(docs/benchmarks.md). Where the runs disagree, one of them exchanged two (or more) fish;
the forward run's tracks show this as a change of their backward partners that closes on
itself (track a's partner goes to track b and b's to a). The fish's body lengths,
measured before and after the dispute, say which run kept them apart; where they do not
differ clearly, the forward run stands. The positions are always the forward run's.

The same lengths also check every contact of two tracks (:func:`check_contacts`): where the
two fish came out of it with each other's lengths, the tracker exchanged them there, and
they are exchanged back. This needs no second run, and it finds the exchanges both runs
made.

Pure pandas / numpy: track tables in, the forward table relabelled out.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

MATCH_MM = 10.0  # a forward and a backward track this close are on the same fish, mm
HOLD_FRAMES = 5  # a new partner counts once the two tracks stay paired this long
SPAN_S = 2.0  # the partner changes of one dispute close within this, s
LENGTH_WINDOW_S = 4.0  # lengths measured this long before and after a dispute, s
LENGTH_GAP_FRAMES = 3  # ... leaving out this many frames next to it
MIN_LENGTHS = 3  # rows with a length a median needs
LENGTH_MARGIN_MM = 1.0  # an exchange wins by this much summed length difference, mm
CONTACT_MM = 10.0  # two tracks this close are in contact, mm
CONTACT_JOIN_FRAMES = 30  # contacts of one pair this close in time are one contact

POSITIONS = ["x", "y", "z"]


def _by_frame(tracks: pd.DataFrame) -> dict:
    return {
        int(f): (g["id"].to_numpy(int), g[POSITIONS].to_numpy(float))
        for f, g in tracks.groupby("frame")
    }


def partner_changes(
    forward: pd.DataFrame,
    backward: pd.DataFrame,
    match_mm: float = MATCH_MM,
    hold: int = HOLD_FRAMES,
) -> list[tuple[int, int, int, int]]:
    """Where a forward track's backward partner changes.

    Per frame the two runs' positions are paired by linear assignment on their distance
    (gated at ``match_mm``); a forward track's partner is the backward track it is paired
    with for ``hold`` frames in a row.

    Parameters
    ----------
    forward, backward : DataFrame
        ``frame, id, x, y, z`` (mm).
    match_mm : float
    hold : int

    Returns
    -------
    list of tuple
        ``(frame, forward id, old partner, new partner)``, in frame order; ``frame`` is
        the first frame of the new pairing.
    """
    fw, bw = _by_frame(forward), _by_frame(backward)
    partner: dict[int, int] = {}
    pending: dict[int, tuple[int, int]] = {}  # forward id -> (candidate partner, since)
    out = []
    for t in sorted(set(fw) & set(bw)):
        (ia, xa), (ib, xb) = fw[t], bw[t]
        d = np.linalg.norm(xa[:, None] - xb[None], axis=-1)
        d = np.where(np.isfinite(d) & (d < match_mm), d, 1e9)
        rows, cols = linear_sum_assignment(d)
        for r, c in zip(rows, cols, strict=True):
            if d[r, c] >= 1e9:
                continue
            f, b = int(ia[r]), int(ib[c])
            if partner.get(f) == b:
                pending.pop(f, None)
                continue
            cand, since = pending.get(f, (b, t))
            if cand != b:
                since = t
            pending[f] = (b, since)
            if t - since + 1 >= hold:
                if f in partner:
                    out.append((since, f, partner[f], b))
                partner[f] = b
                del pending[f]
    out.sort()
    return out


def exchange(dispute: list[tuple[int, int, int, int]]) -> dict[int, int] | None:
    """The forward tracks' exchange the backward run says happened, or None if open.

    Parameters
    ----------
    dispute : list of tuple
        Partner changes (:func:`partner_changes`).

    Returns
    -------
    dict of int to int or None
        Forward id -> the forward id that goes on with its fish after the dispute, for
        the tracks whose partner changed; None unless the changes close on themselves
        (the old partners are the new ones, permuted).
    """
    old: dict[int, int] = {}
    new: dict[int, int] = {}
    for _, f, o, b in dispute:
        old.setdefault(f, o)
        new[f] = b
    changed = [f for f in old if old[f] != new[f]]
    if not changed or {old[f] for f in changed} != {new[f] for f in changed}:
        return None
    who = {new[f]: f for f in changed}
    return {f: who[old[f]] for f in changed}


def disputes(changes: list[tuple[int, int, int, int]], span: int) -> list[list[tuple]]:
    """Partner changes grouped into disputes that close within ``span`` frames.

    A change joins an open dispute that shares a forward track or a partner with it; a
    dispute is done once :func:`exchange` closes it, and dropped when it stays open
    longer than ``span`` frames (e.g. one run lost a fish the other kept).

    Returns
    -------
    list of list of tuple
        In order of their first frame.
    """
    open_: list[list[tuple]] = []
    done = []
    for ch in changes:
        t, f, o, b = ch
        open_ = [d for d in open_ if t - d[0][0] <= span]
        joined = next(
            (d for d in open_ if any(f == g or {o, b} & {p, q} for _, g, p, q in d)), None
        )
        if joined is None:
            joined = [ch]
            open_.append(joined)
        else:
            joined.append(ch)
        if exchange(joined) is not None:
            open_.remove(joined)
            done.append(joined)
    return sorted(done, key=lambda d: d[0][0])


def _median_length(frames: np.ndarray, lengths: np.ndarray, lo: int, hi: int) -> float:
    sel = (frames >= lo) & (frames <= hi) & np.isfinite(lengths)
    return float(np.median(lengths[sel])) if sel.sum() >= MIN_LENGTHS else np.nan


def length_mismatch(
    series: dict[int, tuple[np.ndarray, np.ndarray]],
    mapping: dict[int, int],
    before: tuple[int, int],
    after: tuple[int, int],
) -> float:
    """Summed |median length before - median length after| of the tracks ``mapping`` joins.

    Parameters
    ----------
    series : dict of int to (ndarray, ndarray)
        Track id -> (frames, body lengths in mm, NaN where unknown).
    mapping : dict of int to int
        Track id before the event -> track id after it.
    before, after : tuple of int
        First and last frame of the lengths taken before and after the event.

    Returns
    -------
    float
        mm; NaN if some track has too few lengths on its side.
    """
    total = 0.0
    for a, b in mapping.items():
        total += abs(_median_length(*series[a], *before) - _median_length(*series[b], *after))
    return total


def _lengths_say_exchanged(series, moves: dict, before, after, margin_mm: float) -> bool:
    """Whether the lengths fit ``moves`` better than no exchange, by more than ``margin_mm``
    (:func:`length_mismatch`); False where some length is missing."""
    keep = length_mismatch(series, {f: f for f in moves}, before, after)
    swap = length_mismatch(series, moves, before, after)
    return bool(swap < keep - margin_mm)  # NaN compares False


def _series(tracks: pd.DataFrame, lengths: np.ndarray) -> dict:
    lengths = np.asarray(lengths, float)
    if len(lengths) != len(tracks):
        raise ValueError(f"reconcile: {len(lengths)} lengths for {len(tracks)} track rows")
    frames = tracks["frame"].to_numpy(int)
    ids = tracks["id"].to_numpy(int)
    return {int(i): (frames[ids == i], lengths[ids == i]) for i in np.unique(ids)}


def _cut_frame(tracks: pd.DataFrame, moves: dict[int, int], lo: int, hi: int) -> int:
    """The frame in [lo, hi] where the exchanged tracks are nearest: the smallest summed
    jump from track ``f``'s position at the frame before to ``moves[f]``'s."""
    rows = tracks[tracks["id"].isin(list(moves)) & tracks["frame"].between(lo - 1, hi)]
    pos = {
        (int(i), int(f)): x
        for i, f, x in zip(rows["id"], rows["frame"], rows[POSITIONS].to_numpy(float), strict=True)
    }
    best, at = np.inf, lo
    for t in range(lo, hi + 1):
        ends = [(pos.get((f, t - 1)), pos.get((g, t))) for f, g in moves.items()]
        if any(a is None or b is None for a, b in ends):
            continue
        jump = sum(float(np.linalg.norm(b - a)) for a, b in ends)
        if jump < best:
            best, at = jump, t
    return at


def reconcile(
    forward: pd.DataFrame,
    backward: pd.DataFrame,
    lengths: np.ndarray,
    fps: float,
    margin_mm: float = LENGTH_MARGIN_MM,
) -> tuple[pd.DataFrame, dict]:
    """The forward run with its identities exchanged where the backward run and lengths agree.

    Parameters
    ----------
    forward, backward : DataFrame
        ``frame, id, x, y, z`` (mm): the same recording tracked forward and backward in
        time (the backward run's frames already in forward numbering); ids need not
        correspond.
    lengths : ndarray, shape (len(forward),)
        Body length measured at each forward row, mm; NaN where unknown.
    fps : float
        Frame rate, 1/s.
    margin_mm : float
        The backward run's pairing must fit the lengths better by this much.

    Returns
    -------
    DataFrame
        ``forward`` with ``id`` relabelled from each decided dispute on.
    dict
        ``disputes`` (found), ``exchanged`` (decided for the backward run).
    """
    series = _series(forward, lengths)
    found = disputes(partner_changes(forward, backward), int(round(SPAN_S * fps)))
    window = int(round(LENGTH_WINDOW_S * fps))
    decided = []
    for d in found:
        moves = exchange(d)
        t0, t1 = d[0][0], d[-1][0]
        before = (t0 - LENGTH_GAP_FRAMES - window, t0 - LENGTH_GAP_FRAMES)
        after = (t1 + LENGTH_GAP_FRAMES, t1 + LENGTH_GAP_FRAMES + window)
        if _lengths_say_exchanged(series, moves, before, after, margin_mm):
            decided.append((t0, t1, moves))
    return relabel(forward, decided), {"disputes": len(found), "exchanged": len(decided)}


def contacts(
    tracks: pd.DataFrame, contact_mm: float = CONTACT_MM, join: int = CONTACT_JOIN_FRAMES
) -> list[tuple[int, int, int, int]]:
    """Every contact of two tracks: a run of frames where they are within ``contact_mm``.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id, x, y, z`` (mm).
    contact_mm : float
    join : int
        Runs of one pair at most this many frames apart are one contact.

    Returns
    -------
    list of tuple
        ``(first frame, last frame, id a, id b)`` with ``a < b``, in frame order.
    """
    ids = np.unique(tracks["id"].to_numpy(int))
    frames = np.unique(tracks["frame"].to_numpy(int))
    pos = np.full((len(frames), len(ids), 3), np.nan)
    pos[
        np.searchsorted(frames, tracks["frame"].to_numpy(int)),
        np.searchsorted(ids, tracks["id"].to_numpy(int)),
    ] = tracks[POSITIONS].to_numpy(float)
    out = []
    for a in range(len(ids)):
        d = np.linalg.norm(pos[:, a + 1 :] - pos[:, a : a + 1], axis=-1)  # (frames, later ids)
        for k in range(d.shape[1]):
            close = np.flatnonzero(d[:, k] < contact_mm)  # NaN: not close
            if not len(close):
                continue
            b = int(ids[a + 1 + k])
            for run in np.split(close, np.flatnonzero(np.diff(frames[close]) > join) + 1):
                out.append((int(frames[run[0]]), int(frames[run[-1]]), int(ids[a]), b))
    return sorted(out)


def check_contacts(
    tracks: pd.DataFrame,
    lengths: np.ndarray,
    fps: float,
    margin_mm: float = LENGTH_MARGIN_MM,
    contact_mm: float = CONTACT_MM,
) -> tuple[pd.DataFrame, dict]:
    """The tracks exchanged back wherever two fish came out of a contact with each other's lengths.

    At each contact of two tracks (:func:`contacts`), the median lengths over
    ``LENGTH_WINDOW_S`` before and after it are compared; the windows stop at the pair's
    previous and next contacts, so of several contacts of one pair the one where the
    lengths change takes the exchange. The tracks are exchanged where that fits the
    lengths better by more than ``margin_mm`` (summed over the two).

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id, x, y, z`` (mm), optionally ``restart``.
    lengths : ndarray, shape (len(tracks),)
        Body length at each row, mm; NaN where unknown.
    fps : float
        Frame rate, 1/s.
    margin_mm : float
    contact_mm : float

    Returns
    -------
    DataFrame
        ``tracks`` with ``id`` relabelled from each exchange on (``restart`` set where
        a track takes the other's fish).
    dict
        ``contacts`` (found), ``exchanged`` (undone).
    """
    series = _series(tracks, lengths)
    found = contacts(tracks, contact_mm)
    window = int(round(LENGTH_WINDOW_S * fps))
    gap = LENGTH_GAP_FRAMES
    of_pair: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for t0, t1, a, b in found:
        of_pair.setdefault((a, b), []).append((t0, t1))
    decided = []
    for t0, t1, a, b in found:
        spans = of_pair[(a, b)]
        lo = max([t0 - gap - window, *(e + gap for s, e in spans if e < t0)])
        hi = min([t1 + gap + window, *(s - gap for s, e in spans if s > t1)])
        before, after = (lo, t0 - gap), (t1 + gap, hi)
        if _lengths_say_exchanged(series, {a: b, b: a}, before, after, margin_mm):
            decided.append((t0, t1, {a: b, b: a}))
    return relabel(tracks, decided), {"contacts": len(found), "exchanged": len(decided)}


def relabel(tracks: pd.DataFrame, decided: list[tuple[int, int, dict[int, int]]]) -> pd.DataFrame:
    """The tracks with the fish exchanged between them at each decided event.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id, x, y, z`` (mm), optionally ``restart``.
    decided : list of tuple
        ``(first frame, last frame, moves)`` in frame order; ``moves`` maps a track id to
        the track id that goes on with its fish after the event (ids of ``tracks``).

    Returns
    -------
    DataFrame
        ``tracks`` with ``id`` relabelled from the frame of each event where the tracks
        concerned are nearest; there ``restart`` is set (the fish jumps from one track's
        position to the other's: a new smoother segment).
    """
    frames = tracks["frame"].to_numpy(int)
    ids = tracks["id"].to_numpy(int)
    label = {int(i): int(i) for i in np.unique(ids)}  # track id -> output id
    cuts: list[tuple[int, dict, list]] = []
    for t0, t1, moves in decided:
        new = dict(label)
        for f, g in moves.items():
            new[g] = label[f]
        label = new
        at = _cut_frame(tracks, moves, t0 - HOLD_FRAMES, t1 + HOLD_FRAMES)
        at = max(at, cuts[-1][0] + 1) if cuts else at
        cuts.append((at, label, [label[g] for g in moves.values()]))
    out = tracks.copy()
    relabelled = ids.copy()
    for k, (t, lab, _) in enumerate(cuts):
        t_next = cuts[k + 1][0] if k + 1 < len(cuts) else np.iinfo(np.int64).max
        sel = (frames >= t) & (frames < t_next)
        relabelled[sel] = [lab[i] for i in ids[sel]]
    out["id"] = relabelled
    if "restart" in out:
        for t, _, moved in cuts:
            for i in moved:
                first = out.index[(out["id"] == i) & (out["frame"] >= t)]
                if len(first):
                    out.loc[out.loc[first, "frame"].idxmin(), "restart"] = True
    return out

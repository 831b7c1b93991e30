"""Compiled inner loops of the particle filter (numba).

The tracker's hot path reads the label image under ``n_fish x n_particles x n_points``
ellipse sample points every frame (200 000 lookups for 5 fish) and, in a blob of merged
fish, counts how many other ellipses cover each point. In numpy each step materialises
a full ``(n, P, m)`` array (points, rounded indices, labels), so the work is memory
traffic; here each point is computed, rounded and looked up in one pass.

Every kernel reproduces the numpy reference in :mod:`zf3d.track2d` bit for bit (same
float32 / float64 operations in the same order, no fused multiply-add since
``fastmath`` is off; the transcendental functions stay in numpy), so the tracks do not
depend on which is used. ``tests/unit/test_kernels.py`` checks this on random inputs.
"""

from __future__ import annotations

import numba
import numpy as np

from zf3d.errors import Zf3dError

# Compiled on first use and cached next to this file (``__pycache__``), so later
# processes (Snakemake jobs, chunk workers) load them instead of compiling (numba and
# the cached kernels load in about 0.3 s; compiling them all takes a few seconds).
_jit = numba.njit(cache=True, nogil=True)


@_jit
def _ellipse_labels(px, py, cos, sin, half_major, half_minor, ux, uy, labels, out, pts, counts):
    n, n_part = px.shape
    m = ux.shape[0]
    h, w = labels.shape
    lo = np.float32(-1.0)
    wf, hf = np.float32(w), np.float32(h)
    half = np.float32(1.5)
    keep = pts.shape[0] > 0
    n_count = counts.shape[1]
    for i in range(n):
        ha, hb = half_major[i], half_minor[i]
        for p in range(n_part):
            c, s = cos[i, p], sin[i, p]
            x0, y0 = px[i, p], py[i, p]
            for j in range(m):
                u = ux[j] * ha
                v = uy[j] * hb
                x = x0 + c * u - s * v
                y = y0 + s * u + c * v
                if keep:
                    pts[i, p, j, 0] = x
                    pts[i, p, j, 1] = y
                # as track2d.lookup_padded: clip to the one-pixel border, round by +1.5
                # and truncation, then shift back by the border
                xi = np.int32(min(max(x, lo), wf) + half) - 1
                yi = np.int32(min(max(y, lo), hf) + half) - 1
                lab = labels[yi, xi] if 0 <= xi < w and 0 <= yi < h else 0
                out[i, p, j] = lab
                if lab < n_count:
                    counts[i, lab] += 1
    return out


def ellipse_labels(
    pos: np.ndarray,
    major: np.ndarray,
    minor: np.ndarray,
    angle_deg: np.ndarray,
    unit: np.ndarray,
    labels: np.ndarray,
    points: bool = False,
    n_labels: int = 0,
) -> np.ndarray | tuple[np.ndarray, ...]:
    """Labels under the sample points of every particle's ellipse.

    Equal to ``lookup_labels(labels, ellipse_points(pos, major[:, None], minor[:, None],
    angle_deg, unit))`` of :mod:`zf3d.track2d`, without the intermediate arrays.

    Parameters
    ----------
    pos : ndarray, shape (n, P, 2)
        Particle centres, px.
    major, minor : ndarray, shape (n,)
        Full axes per fish, px.
    angle_deg : ndarray, shape (n, P)
        Major axis directions, deg.
    unit : ndarray, shape (m, 2)
        Points in the unit disc.
    labels : ndarray, shape (h, w), int32
        Label image (0 = background); points outside it read 0.
    points : bool
        Also return the points (those of :func:`zf3d.track2d.ellipse_points`).
    n_labels : int
        If > 0, also return how many of each fish's points read each label
        ``0 .. n_labels - 1`` (:func:`label_counts`, counted in the same pass).

    Returns
    -------
    labels : ndarray, shape (n, P, m), int32
    points : ndarray, shape (n, P, m, 2), float32
        Only with ``points=True``; px.
    counts : ndarray, shape (n, n_labels), int64
        Only with ``n_labels > 0``.
    """
    f4 = np.float32
    pos = np.asarray(pos, dtype=f4)
    th = np.radians(np.asarray(angle_deg, dtype=f4))
    unit = np.asarray(unit, dtype=f4)
    n, n_part = th.shape
    out = np.empty((n, n_part, unit.shape[0]), dtype=np.int32)
    pts = np.empty((n, n_part, unit.shape[0], 2) if points else (0, 0, 0, 2), dtype=f4)
    counts = np.zeros((n, max(int(n_labels), 0)), dtype=np.int64)
    _ellipse_labels(
        np.ascontiguousarray(pos[..., 0]),
        np.ascontiguousarray(pos[..., 1]),
        np.cos(th),
        np.sin(th),
        f4(0.5) * np.asarray(major, dtype=f4),
        f4(0.5) * np.asarray(minor, dtype=f4),
        np.ascontiguousarray(unit[:, 0]),
        np.ascontiguousarray(unit[:, 1]),
        np.ascontiguousarray(labels, dtype=np.int32),
        out,
        pts,
        counts,
    )
    extra = ((pts,) if points else ()) + ((counts,) if n_labels > 0 else ())
    return (out, *extra) if extra else out


@_jit
def _label_counts(point_labels, n_labels):
    n, n_part, m = point_labels.shape
    out = np.zeros((n, n_labels), dtype=np.int64)
    for i in range(n):
        for p in range(n_part):
            for j in range(m):
                lab = point_labels[i, p, j]
                if 0 <= lab < n_labels:
                    out[i, lab] += 1
    return out


def label_counts(point_labels: np.ndarray, n_labels: int) -> np.ndarray:
    """How many of each fish's sample points read each label.

    Parameters
    ----------
    point_labels : ndarray, shape (n, P, m), int
        Labels in ``0 .. n_labels - 1`` (others are not counted).
    n_labels : int

    Returns
    -------
    ndarray, shape (n, n_labels), int64
    """
    return _label_counts(np.ascontiguousarray(point_labels), int(n_labels))


@_jit
def _label_fractions(point_labels, label, out):
    n, n_part, m = point_labels.shape
    for i in range(n):
        for p in range(n_part):
            k = 0
            if label[i] > 0:
                for j in range(m):
                    if point_labels[i, p, j] == label[i]:
                        k += 1
            out[i, p] = k / m
    return out


def label_fractions(point_labels: np.ndarray, label: np.ndarray) -> np.ndarray:
    """Fraction of each particle's points that read its fish's label (eq. (8)).

    Parameters
    ----------
    point_labels : ndarray, shape (n, P, m), int
    label : ndarray, shape (n,), int
        One label per fish; <= 0 = none (fraction 0).

    Returns
    -------
    ndarray, shape (n, P), float64
    """
    n, n_part, _ = point_labels.shape
    return _label_fractions(
        np.ascontiguousarray(point_labels),
        np.ascontiguousarray(label, dtype=np.int64),
        np.empty((n, n_part)),
    )


@_jit
def _cover(x, y, cx, cy, cos, sin, sa, sb, skip):
    """Ellipses other than ``skip`` that contain the point (x, y)."""
    k = 0
    for e in range(cx.shape[0]):
        if e != skip and _inside(x, y, cx, cy, cos, sin, sa, sb, e):
            k += 1
    return k


@_jit
def _inside(x, y, cx, cy, cos, sin, sa, sb, e):
    """Ellipse ``e`` contains the point (x, y)."""
    dx = x - cx[e]
    dy = y - cy[e]
    # the order of track2d's former numpy: (dx c + dy s) / sa, (dx (-s) + dy c) / sb
    u = (dx * cos[e] + dy * sin[e]) / sa[e]
    v = (dx * -sin[e] + dy * cos[e]) / sb[e]
    return u * u + v * v <= 1.0


@_jit
def _ellipse_cover(x, y, cx, cy, cos, sin, sa, sb, out):
    for q in range(x.shape[0]):
        out[q] = _cover(np.float64(x[q]), np.float64(y[q]), cx, cy, cos, sin, sa, sb, -1)
    return out


def ellipse_cover_counts(
    x: np.ndarray,
    y: np.ndarray,
    centres: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    half_major: np.ndarray,
    half_minor: np.ndarray,
) -> np.ndarray:
    """How many ellipses contain each point (the loop of :func:`zf3d.track2d.ellipse_cover`).

    Parameters
    ----------
    x, y : ndarray, shape (q,), float32 or float64
        Points, px (the arithmetic is float64).
    centres : ndarray, shape (J, 2)
        Ellipse centres, px.
    cos, sin : ndarray, shape (J,)
        Cosine and sine of the major axis directions.
    half_major, half_minor : ndarray, shape (J,)
        Half axes, px (> 0).

    Returns
    -------
    ndarray, shape (q,), int64
    """
    return _ellipse_cover(
        np.ascontiguousarray(x),
        np.ascontiguousarray(y),
        *_ellipse_args(centres, cos, sin, half_major, half_minor),
        np.empty(np.shape(x), dtype=np.int64),
    )


def _ellipse_args(centres, cos, sin, half_major, half_minor) -> tuple[np.ndarray, ...]:
    """Ellipses as the kernels take them: ``cx, cy, cos, sin, half_major, half_minor``,
    each (J,) contiguous float64."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 2)
    rest = (np.ascontiguousarray(a, dtype=np.float64) for a in (cos, sin, half_major, half_minor))
    return (np.ascontiguousarray(c[:, 0]), np.ascontiguousarray(c[:, 1]), *rest)


# numpy sums up to this many values in one unrolled block (PW_BLOCKSIZE, loops_utils.h)
PAIRWISE_BLOCK = 128


@_jit
def _block_sum(a, n):
    # numpy's pairwise summation of n <= PAIRWISE_BLOCK values, so that a mean here
    # equals ndarray.mean's bit for bit (not recursive: numba's cache fails on recursion)
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
    i = 8
    while i < n - n % 8:
        r0 += a[i]
        r1 += a[i + 1]
        r2 += a[i + 2]
        r3 += a[i + 3]
        r4 += a[i + 4]
        r5 += a[i + 5]
        r6 += a[i + 6]
        r7 += a[i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[i]
        i += 1
    return res


@_jit
def _joint_means(pts, on, cx, cy, cos, sin, sa, sb, skip, powers, outside, lo, hi, out):
    n_part, q = on.shape
    xs, ys = np.empty(q), np.empty(q)
    cnt = np.empty(q, dtype=np.int64)
    val = np.empty(q)
    for p in range(n_part):
        for j in range(q):
            xs[j] = np.float64(pts[p, j, 0])
            ys[j] = np.float64(pts[p, j, 1])
            cnt[j] = 0
        # ellipse by ellipse over all points (a loop the compiler vectorises), each test
        # the arithmetic of _cover, so the counts are those of _cover bit for bit
        for e in range(cx.shape[0]):
            if e == skip:
                continue
            # an ellipse farther from the particle's bounding box than its larger half
            # axis (+ 1 px against rounding) contains none of its points
            gx = max(lo[p, 0] - cx[e], cx[e] - hi[p, 0], 0.0)
            gy = max(lo[p, 1] - cy[e], cy[e] - hi[p, 1], 0.0)
            reach = max(sa[e], sb[e]) + 1.0
            if gx * gx + gy * gy > reach * reach:
                continue
            ce, se, ae, be = cos[e], sin[e], sa[e], sb[e]
            for j in range(q):
                dx = xs[j] - cx[e]
                dy = ys[j] - cy[e]
                u = (dx * ce + dy * se) / ae
                v = (dx * -se + dy * ce) / be
                if u * u + v * v <= 1.0:
                    cnt[j] += 1
        for j in range(q):
            val[j] = powers[cnt[j]] if on[p, j] else -outside
        out[p] = _block_sum(val, q) / q
    return out


def joint_means(
    pts: np.ndarray,
    on_blob: np.ndarray,
    centres: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    half_major: np.ndarray,
    half_minor: np.ndarray,
    skip: int,
    powers: np.ndarray,
    outside: float,
    box: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """One fish's particle scores in a merged blob (the inner step of
    :func:`zf3d.track2d.joint_weights`).

    Each particle scores the mean over its points of ``powers[c]`` on the blob, where ``c``
    counts the ellipses other than ``skip`` that cover the point, and ``-outside`` off it.

    Parameters
    ----------
    pts : ndarray, shape (P, q, 2), float32
        The particles' ellipse sample points, px.
    on_blob : ndarray, shape (P, q), bool
    centres : ndarray, shape (J, 2)
        The fish's current ellipses, px.
    cos, sin, half_major, half_minor : ndarray, shape (J,)
        Their axis directions and half axes (px, > 0).
    skip : int
        The fish scored (its own ellipse does not count).
    powers : ndarray, shape (J,)
        ``overlap ** c`` for ``c = 0 .. J - 1``.
    outside : float
    box : tuple of ndarray, shape (P, 2) each, optional
        Each particle's points' bounding box (:func:`point_boxes`; computed if not given, a
        caller that scores the same points several times passes it). An ellipse farther
        from a particle's box than its larger half axis + 1 px is not tested against its
        points: none of them can be inside (this takes ``cos**2 + sin**2 == 1`` and
        positive half axes, as :func:`zf3d.track2d.joint_weights` gives).

    Returns
    -------
    ndarray, shape (P,), float64
    """
    if on_blob.shape[-1] > PAIRWISE_BLOCK:
        raise Zf3dError(
            f"joint_means: {on_blob.shape[-1]} sample points per ellipse; at most "
            f"{PAIRWISE_BLOCK} (the block numpy sums in one piece)"
        )
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    lo, hi = point_boxes(pts) if box is None else box
    if np.shape(lo) != (pts.shape[0], 2) or np.shape(hi) != (pts.shape[0], 2):
        raise Zf3dError(
            f"joint_means: box shapes {np.shape(lo)} / {np.shape(hi)}; expected "
            f"({pts.shape[0]}, 2) each (one box per particle, point_boxes(pts))"
        )
    return _joint_means(
        pts,
        np.ascontiguousarray(on_blob, dtype=np.bool_),
        *_ellipse_args(centres, cos, sin, half_major, half_minor),
        int(skip),
        np.asarray(powers, dtype=np.float64),
        float(outside),
        np.ascontiguousarray(lo, dtype=np.float64),
        np.ascontiguousarray(hi, dtype=np.float64),
        np.empty(on_blob.shape[0]),
    )


@_jit
def _point_boxes(pts, lo, hi):
    n, q = pts.shape[0], pts.shape[1]
    for i in range(n):
        x0 = x1 = np.float64(pts[i, 0, 0])
        y0 = y1 = np.float64(pts[i, 0, 1])
        for j in range(1, q):
            x, y = np.float64(pts[i, j, 0]), np.float64(pts[i, j, 1])
            x0, x1 = min(x0, x), max(x1, x)
            y0, y1 = min(y0, y), max(y1, y)
        lo[i, 0], lo[i, 1], hi[i, 0], hi[i, 1] = x0, y0, x1, y1


def point_boxes(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes of point sets.

    Parameters
    ----------
    pts : ndarray, shape (..., q, 2)
        Points, px (q >= 1).

    Returns
    -------
    lo, hi : ndarray, shape (..., 2), float64
        Smallest and largest x and y of each set (``pts.min(axis=-2)`` and
        ``pts.max(axis=-2)`` where there is no NaN).
    """
    pts = np.asarray(pts)
    lead, q = pts.shape[:-2], pts.shape[-2]
    flat = np.ascontiguousarray(pts.reshape(-1, q, 2))
    lo, hi = np.empty((flat.shape[0], 2)), np.empty((flat.shape[0], 2))
    _point_boxes(flat, lo, hi)
    return lo.reshape(*lead, 2), hi.reshape(*lead, 2)


@_jit
def _shared_coverage(lab, pts, member, cx, cy, cos, sin, sa, sb, share, own):
    n, n_part, m = lab.shape
    val, mine = np.empty(m), np.empty(m)
    near = np.empty(cx.shape[0], dtype=np.int64)
    for i in range(n):
        skip = member[i]
        for p in range(n_part):
            # the ellipses near the particle's points' bounding box: the others contain none
            x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
            for j in range(m):
                x, y = np.float64(pts[i, p, j, 0]), np.float64(pts[i, p, j, 1])
                x0, x1 = min(x0, x), max(x1, x)
                y0, y1 = min(y0, y), max(y1, y)
            n_near = 0
            for e in range(cx.shape[0]):
                gx = max(x0 - cx[e], cx[e] - x1, 0.0)
                gy = max(y0 - cy[e], cy[e] - y1, 0.0)
                reach = max(sa[e], sb[e]) + 1.0
                if e != skip and gx * gx + gy * gy <= reach * reach:
                    near[n_near] = e
                    n_near += 1
            for j in range(m):
                if lab[i, p, j] <= 0:
                    val[j] = 0.0
                    mine[j] = 0.0
                    continue
                x, y = np.float64(pts[i, p, j, 0]), np.float64(pts[i, p, j, 1])
                k = 0
                for t in range(n_near):
                    if _inside(x, y, cx, cy, cos, sin, sa, sb, near[t]):
                        k += 1
                val[j] = 1.0 / (1.0 + np.float64(k))
                mine[j] = 1.0 if k == 0 else 0.0
            share[i, p] = _block_sum(val, m) / m
            own[i, p] = _block_sum(mine, m) / m
    return share, own


def shared_coverage(
    point_labels: np.ndarray,
    pts: np.ndarray,
    member: np.ndarray,
    centres: np.ndarray,
    cos: np.ndarray,
    sin: np.ndarray,
    half_major: np.ndarray,
    half_minor: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each particle's share of its points on foreground, a point that ``k`` other fish's
    ellipses contain counting ``1 / (1 + k)`` (the inner step of
    :func:`zf3d.track3d.coverage`), and the share that no other ellipse contains.

    Parameters
    ----------
    point_labels : ndarray, shape (n, P, m), int32
        Labels under the particles' sample points (:func:`ellipse_labels`; 0 = background).
    pts : ndarray, shape (n, P, m, 2), float32
        The sample points, px.
    member : ndarray, shape (n,), int
        Which of the ellipses is fish ``i``'s own (not counted for it); -1 for none.
    centres : ndarray, shape (J, 2)
        The ellipses that can cover a point, px.
    cos, sin, half_major, half_minor : ndarray, shape (J,)
        Their axis directions and half axes (px, > 0; ``cos**2 + sin**2 == 1``: an
        ellipse farther from a particle's points' bounding box than its larger half
        axis + 1 px is not tested).

    Returns
    -------
    share, own : ndarray, shape (n, P), float64
        Equal bit for bit to the numpy means over the points.
    """
    n, n_part, m = point_labels.shape
    if m > PAIRWISE_BLOCK:
        raise Zf3dError(
            f"shared_coverage: {m} sample points per ellipse; at most {PAIRWISE_BLOCK} "
            "(the block numpy sums in one piece)"
        )
    return _shared_coverage(
        np.ascontiguousarray(point_labels, dtype=np.int32),
        np.ascontiguousarray(pts, dtype=np.float32),
        np.ascontiguousarray(member, dtype=np.int64),
        *_ellipse_args(centres, cos, sin, half_major, half_minor),
        np.empty((n, n_part)),
        np.empty((n, n_part)),
    )

"""The compiled kernels equal the numpy formulas they replace, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from zf3d.errors import Zf3dError
from zf3d.kernels import (
    ellipse_cover_counts,
    ellipse_labels,
    joint_means,
    label_counts,
    label_fractions,
    point_boxes,
    shared_coverage,
)
from zf3d.track2d import ellipse_cover, ellipse_points, lookup_labels, unit_disc_points


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ellipse_labels_equal_numpy_points_and_lookup(seed):
    rng = np.random.default_rng(seed)
    h, w = 97, 131
    labels = rng.integers(0, 6, (h, w)).astype(np.int32)
    n, n_part = 4, 300
    # centres beyond the image on every side: points off the image read 0
    xs, ys = rng.uniform(-25, w + 25, (n, n_part)), rng.uniform(-25, h + 25, (n, n_part))
    pos = np.stack([xs, ys], -1)
    major, minor = rng.uniform(2, 60, n), rng.uniform(1, 15, n)
    delta = rng.uniform(-180, 180, (n, n_part))
    unit = unit_disc_points()
    ref = lookup_labels(labels, ellipse_points(pos, major[:, None], minor[:, None], delta, unit))
    got = ellipse_labels(pos, major, minor, delta, unit, labels)
    assert got.dtype == np.int32 and got.shape == (n, n_part, len(unit))
    np.testing.assert_array_equal(got, ref)
    assert (got == 0).any() and (got > 0).any()


def test_ellipse_labels_round_half_pixels_like_the_lookup():
    # centres on pixel edges (x.5), where rounding decides the pixel
    labels = np.arange(1, 26, dtype=np.int32).reshape(5, 5)
    pos = np.array([[[0.5, 0.5], [1.5, 3.5], [-0.5, 2.0], [4.5, 4.49], [-0.51, 0.0]]])
    delta = np.zeros((1, 5))
    unit = np.zeros((1, 2))  # the centre only
    ref = lookup_labels(labels, ellipse_points(pos, np.ones((1, 1)), np.ones((1, 1)), delta, unit))
    got = ellipse_labels(pos, np.ones(1), np.ones(1), delta, unit, labels)
    np.testing.assert_array_equal(got, ref)
    assert got[0, :, 0].tolist() == [7, 23, 11, 0, 0]


def test_label_counts_equal_bincount():
    rng = np.random.default_rng(3)
    pl = rng.integers(0, 7, (3, 50, 20))
    got = label_counts(pl, 7)
    ref = np.stack([np.bincount(row.ravel(), minlength=7) for row in pl])
    np.testing.assert_array_equal(got, ref)
    # labels beyond the count are not counted
    assert label_counts(pl, 3).sum() == (pl < 3).sum()


def test_ellipse_cover_counts_equal_the_numpy_formula():
    rng = np.random.default_rng(4)
    x, y = rng.uniform(0, 100, 5000), rng.uniform(0, 100, 5000)
    centres = rng.uniform(20, 80, (4, 2))
    major, minor, ang = rng.uniform(10, 60, 4), rng.uniform(2, 12, 4), rng.uniform(-180, 180, 4)
    th = np.radians(ang)
    sa, sb = np.maximum(0.5 * major, 1.0), np.maximum(0.5 * minor, 1.0)
    dx, dy = x[:, None] - centres[:, 0], y[:, None] - centres[:, 1]
    u = (dx * np.cos(th) + dy * np.sin(th)) / sa
    v = (dx * -np.sin(th) + dy * np.cos(th)) / sb
    ref = (u * u + v * v <= 1.0).sum(axis=1)
    got = ellipse_cover_counts(x, y, centres, np.cos(th), np.sin(th), sa, sb)
    np.testing.assert_array_equal(got, ref)
    assert ref.max() >= 2  # the test set has overlapping ellipses
    # the track2d wrapper: any leading shape, and no ellipses
    pts = np.stack([x, y], -1).reshape(50, 100, 2)
    got = ellipse_cover(pts, centres, major, minor, ang)
    np.testing.assert_array_equal(got, ref.reshape(50, 100))
    assert not ellipse_cover(pts, np.zeros((0, 2)), [], [], []).any()


def test_ellipse_labels_points_equal_ellipse_points():
    rng = np.random.default_rng(5)
    labels = rng.integers(0, 3, (40, 50)).astype(np.int32)
    pos = rng.uniform(0, 50, (2, 30, 2))
    major, minor, delta = np.array([20.0, 9.0]), np.array([5.0, 3.0]), rng.uniform(-90, 90, (2, 30))
    unit = unit_disc_points()
    lab, pts = ellipse_labels(pos, major, minor, delta, unit, labels, points=True)
    ref = ellipse_points(pos, major[:, None], minor[:, None], delta, unit)
    assert pts.dtype == np.float32
    np.testing.assert_array_equal(pts, ref)
    np.testing.assert_array_equal(lab, ellipse_labels(pos, major, minor, delta, unit, labels))


def _ellipses(rng, n, span, major_range, minor_range):
    """n random ellipses: centres, full axes, angles (deg and rad), half axes (>= 1)."""
    centres = rng.uniform(*span, (n, 2))
    major, minor = rng.uniform(*major_range, n), rng.uniform(*minor_range, n)
    ang = rng.uniform(-180, 180, n)
    sa, sb = np.maximum(0.5 * major, 1.0), np.maximum(0.5 * minor, 1.0)
    return centres, major, minor, ang, np.radians(ang), sa, sb


@pytest.mark.parametrize("q", [5, 8, 80, 128])
def test_joint_means_equal_numpy_where_and_mean(q):
    rng = np.random.default_rng(q)
    n_part, n_fish = 200, 4
    pts = rng.uniform(0, 100, (n_part, q, 2)).astype(np.float32)
    on = rng.random((n_part, q)) < 0.7
    centres, major, minor, ang, th, sa, sb = _ellipses(rng, n_fish, (30, 70), (20, 60), (5, 15))
    powers = 0.35 ** np.arange(n_fish)
    for skip in range(n_fish):
        others = np.arange(n_fish) != skip
        cover = ellipse_cover(pts, centres[others], major[others], minor[others], ang[others])
        ref = np.where(on, powers[cover], -0.5).mean(axis=-1)
        got = joint_means(pts, on, centres, np.cos(th), np.sin(th), sa, sb, skip, powers, 0.5)
        np.testing.assert_array_equal(got, ref)


def test_joint_means_skip_far_ellipses_without_changing_the_scores():
    # compact particles (real ellipses) near and far from the others: the bounding-box
    # skip must leave every score equal to the exhaustive count's
    rng = np.random.default_rng(7)
    n_part, n_fish = 300, 5
    unit = unit_disc_points(80)
    centres, major, minor, ang, th, sa, sb = _ellipses(rng, n_fish, (0, 200), (20, 40), (5, 10))
    powers = 0.6 ** np.arange(n_fish)
    pos = rng.uniform(0, 200, (1, n_part, 2))
    delta = rng.uniform(-180, 180, (1, n_part))
    pts = ellipse_points(pos, np.array([[30.0]]), np.array([[8.0]]), delta, unit)[0]
    on = rng.random(pts.shape[:2]) < 0.8
    lo, hi = point_boxes(pts)
    np.testing.assert_array_equal(lo, pts.min(axis=1))
    np.testing.assert_array_equal(hi, pts.max(axis=1))
    skipped = 0
    for skip in range(n_fish):
        others = np.arange(n_fish) != skip
        cover = ellipse_cover(pts, centres[others], major[others], minor[others], ang[others])
        ref = np.where(on, powers[cover], 0.0).mean(axis=-1)
        got = joint_means(pts, on, centres, np.cos(th), np.sin(th), sa, sb, skip, powers, 0.0)
        np.testing.assert_array_equal(got, ref)
        gap = np.maximum(np.maximum(lo[:, None] - centres[None], centres[None] - hi[:, None]), 0)
        skipped += int((np.hypot(*gap.transpose(2, 0, 1))[:, others] > sa[others] + 1).sum())
    assert skipped > n_part  # the far case was exercised
    with pytest.raises(Zf3dError, match="box shapes"):
        joint_means(pts, on, centres, np.cos(th), np.sin(th), sa, sb, 0, powers, 0.0, (lo, hi[:-1]))


def test_joint_means_refuse_more_points_than_one_summation_block():
    pts, on = np.zeros((3, 129, 2), np.float32), np.ones((3, 129), bool)
    one = np.ones(1)
    with pytest.raises(Zf3dError, match="at most 128"):
        joint_means(pts, on, np.zeros((1, 2)), one, 0 * one, one, one, 0, one, 0.5)


def test_ellipse_labels_count_the_labels_in_the_same_pass():
    rng = np.random.default_rng(6)
    labels = rng.integers(0, 5, (30, 40)).astype(np.int32)
    pos = rng.uniform(-5, 45, (3, 20, 2))
    major, minor, delta = np.full(3, 12.0), np.full(3, 4.0), rng.uniform(-90, 90, (3, 20))
    unit = unit_disc_points()
    lab, counts = ellipse_labels(pos, major, minor, delta, unit, labels, n_labels=5)
    np.testing.assert_array_equal(counts, label_counts(lab, 5))
    lab2, pts, counts3 = ellipse_labels(pos, major, minor, delta, unit, labels, True, 3)
    np.testing.assert_array_equal(lab2, lab)
    np.testing.assert_array_equal(counts3, counts[:, :3])
    assert pts.shape == (*lab.shape, 2)


def test_label_fractions_equal_the_mean_of_matches():
    rng = np.random.default_rng(7)
    pl = rng.integers(0, 4, (3, 60, 80))
    label = np.array([2, 0, 3])
    got = label_fractions(pl, label)
    ref = (pl == label[:, None, None]).mean(axis=-1)
    ref[1] = 0.0  # no blob: weight 0 (not the share of background points)
    np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_shared_coverage_equals_the_numpy_means(seed):
    # five fish close together, 64 particles each, over one label image of three blobs
    rng = np.random.default_rng(seed)
    n, P = 5, 64
    unit = unit_disc_points(48)
    labels = np.zeros((120, 160), np.int32)
    labels[20:60, 20:90], labels[70:110, 60:140], labels[30:50, 100:150] = 1, 2, 3
    pos = rng.uniform([40, 30], [100, 80], (n, 1, 2)) + rng.normal(0, 5, (n, P, 2))
    major, minor = rng.uniform(20, 50, n), rng.uniform(5, 12, n)
    angle = rng.uniform(-180, 180, (n, P))
    lab, pts = ellipse_labels(pos, major, minor, angle, unit, labels, points=True)
    # the fish's predicted ellipses; fish 3 is not among them (not yet seen)
    idx = np.array([0, 1, 2, 4])
    centres, th = pos[idx, 0], np.radians(angle[idx, 0])
    ell = (centres, np.cos(th), np.sin(th), 0.5 * major[idx], 0.5 * minor[idx])
    member = np.array([0, 1, 2, -1, 3])
    share, own = shared_coverage(lab, pts, member, *ell)
    # the numpy formula: a point on foreground that k others contain counts 1 / (1 + k)
    fg = (lab > 0).astype(np.float64)
    weight = np.ones_like(fg)
    for i in range(n):
        o = np.arange(len(idx)) != member[i]
        q = pts[i][fg[i] > 0]
        c, co, si, ha, hb = (a[o] for a in ell)
        k = ellipse_cover_counts(q[:, 0], q[:, 1], c, co, si, ha, hb)
        weight[i][fg[i] > 0] = 1.0 / (1.0 + k)
    np.testing.assert_array_equal(share, (fg * weight).mean(axis=2))
    np.testing.assert_array_equal(own, (fg * (weight == 1.0)).mean(axis=2))
    assert 0 < (weight < 1).mean() < 0.5 and (own < share).any()  # the set has shared points
    with pytest.raises(Zf3dError, match="at most 128"):
        shared_coverage(np.zeros((1, 1, 200), np.int32), np.zeros((1, 1, 200, 2)), [-1], *ell)

"""Tests of zf3d.detect: background, polarity, mask, PCA ellipses, blobs."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from zf3d.detect import (
    BLOB_COLUMNS,
    BlobTable,
    arena_polygon,
    ellipse_pca,
    estimate_background,
    find_blobs,
    find_round_arena,
    foreground_mask,
    kth_smallest_uint8,
    mask_from_contrast,
    polarity,
    row_bands,
)
from zf3d.errors import Zf3dError

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _ellipse_mask(shape, centre, axes_full, angle):
    img = np.zeros(shape, np.uint8)
    # cv2.ellipse takes semi-axes; draw at 16x sub-pixel precision
    c = tuple(int(round(v * 16)) for v in centre)
    ax = tuple(int(round(v * 8)) for v in axes_full)
    cv2.ellipse(img, c, ax, angle, 0, 360, 255, -1, cv2.LINE_8, 4)
    return img > 0


def _ellipse_pixels(shape, centre, axes_full, angle):
    """Pixels whose centres lie inside the ellipse (exact rasterisation)."""
    yy, xx = np.mgrid[: shape[0], : shape[1]].astype(float)
    th = np.radians(angle)
    dx, dy = xx - centre[0], yy - centre[1]
    u = np.cos(th) * dx + np.sin(th) * dy
    v = -np.sin(th) * dx + np.cos(th) * dy
    return (u / (axes_full[0] / 2)) ** 2 + (v / (axes_full[1] / 2)) ** 2 <= 1.0


@pytest.mark.parametrize("angle", [0.0, 30.0, 75.0, -45.0, 90.0])
def test_ellipse_pca_recovers_rasterised_ellipse(angle):
    mask = _ellipse_pixels((200, 200), (101.3, 97.6), (60.0, 20.0), angle)
    ys, xs = np.nonzero(mask)
    cx, cy, major, minor, ang = ellipse_pca(xs, ys)
    assert cx == pytest.approx(101.3, abs=0.2)
    assert cy == pytest.approx(97.6, abs=0.2)
    assert major == pytest.approx(60.0, rel=0.03)
    assert minor == pytest.approx(20.0, rel=0.03)
    d = (ang - angle + 90.0) % 180.0 - 90.0
    assert abs(d) < 1.0
    assert -90.0 < ang <= 90.0


def test_ellipse_pca_rejects_empty():
    with pytest.raises(Zf3dError):
        ellipse_pca(np.zeros(0), np.zeros(0))


def test_find_blobs_on_drawn_image():
    mask = np.zeros((120, 160), bool)
    mask |= _ellipse_mask(mask.shape, (40.0, 40.0), (30.0, 10.0), 20.0)
    mask |= _ellipse_mask(mask.shape, (110.0, 80.0), (40.0, 12.0), -60.0)
    mask[5, 150] = True  # speck below min_area
    labels, blobs = find_blobs(mask, min_area=15)
    assert labels.dtype == np.int32
    assert len(blobs) == 2
    assert set(np.unique(labels)) == {0, 1, 2}
    b = blobs.to_frame().sort_values("x").reset_index(drop=True)
    assert b.loc[0, "x"] == pytest.approx(40.0, abs=0.3)
    assert b.loc[1, "y"] == pytest.approx(80.0, abs=0.3)
    assert b.loc[0, "major"] == pytest.approx(30.0, rel=0.05)
    assert b.loc[1, "minor"] == pytest.approx(12.0, rel=0.08)
    assert b.loc[0, "angle"] == pytest.approx(20.0, abs=2.0)
    assert b.loc[1, "angle"] == pytest.approx(-60.0, abs=2.0)
    # per-blob moments agree with ellipse_pca on the blob's own pixels
    for _, row in blobs.to_frame().iterrows():
        ys, xs = np.nonzero(labels == row["label"])
        ref = ellipse_pca(xs, ys)
        np.testing.assert_allclose(
            [row.x, row.y, row.major, row.minor, row.angle], ref, rtol=1e-6, atol=1e-6
        )
        assert row["area"] == xs.size


def test_find_blobs_empty_mask():
    labels, blobs = find_blobs(np.zeros((10, 10), bool), 5)
    assert len(blobs) == 0 and labels.max() == 0


def _moving_blob_frames(n=15, dark=True):
    rng = np.random.default_rng(1)
    frames = []
    for i in range(n):
        f = np.full((60, 100), 180.0) + rng.normal(0, 3, (60, 100))
        x = 5 + 6 * i
        f[25:35, x : x + 10] += -100 if dark else 60
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
    return np.stack(frames)


def test_background_median_ignores_moving_blob():
    frames = _moving_blob_frames()
    bg = estimate_background(frames)
    assert bg.dtype == np.float32 and bg.shape == (60, 100)
    assert np.abs(bg - 180).max() < 15


@pytest.mark.parametrize("n", [1, 2, 7, 60, 300])
def test_background_median_of_uint8_frames_equals_numpy(n):
    rng = np.random.default_rng(n)
    frames = rng.integers(0, 256, (n, 21, 19)).astype(np.uint8)
    frames[:, 0, 0] = 255  # the extremes
    frames[:, 0, 1] = 0
    bg = estimate_background(frames)
    np.testing.assert_array_equal(bg, np.median(frames, axis=0).astype(np.float32))
    for k in {0, (n - 1) // 2, n - 1}:
        ref = np.sort(frames, axis=0)[k]
        np.testing.assert_array_equal(kth_smallest_uint8(frames, k), ref)
    with pytest.raises(Zf3dError, match="k < n"):
        kth_smallest_uint8(frames, n)


def test_polarity_and_mask():
    for dark in (True, False):
        frames = _moving_blob_frames(dark=dark)
        bg = estimate_background(frames)
        pol = polarity(frames, bg)
        assert pol == ("dark" if dark else "bright")
        mask = foreground_mask(frames[3], bg, 25, pol)
        assert mask.dtype == bool
        assert mask[25:35, 23:33].all()
        assert mask.sum() == 100
        # the wrong polarity sees nothing
        other = "bright" if dark else "dark"
        assert foreground_mask(frames[3], bg, 25, other).sum() == 0


def test_mask_rejects_bad_input():
    with pytest.raises(Zf3dError):
        foreground_mask(np.zeros((5, 5), np.uint8), np.zeros((6, 5)), 25, "dark")
    with pytest.raises(Zf3dError):
        foreground_mask(np.zeros((5, 5), np.uint8), np.zeros((5, 5)), 25, "grey")


def test_split_blobs_separates_touching_bodies():
    from zf3d.detect import contrast, split_blobs

    bg = np.full((80, 120), 200.0, np.float32)
    img = np.full((80, 120), 200, np.uint8)
    cv2.ellipse(img, ((40, 40), (30, 8), 0), 80, -1)  # two dark bodies ...
    cv2.ellipse(img, ((80, 42), (30, 8), 10), 80, -1)
    cv2.line(img, (55, 40), (65, 41), 165, 3)  # ... touching by faint fins
    cv2.ellipse(img, ((60, 12), (26, 6), 0), 90, -1)  # a lone fish with a faint tail
    cv2.line(img, (73, 12), (90, 12), 170, 2)
    diff = contrast(img, bg, "dark")
    mask = foreground_mask(img, bg, 25, "dark")
    labels, blobs = find_blobs(mask, 15)
    assert len(blobs) == 2
    single = float(blobs["area"].min())  # columns are ndarrays
    lab2, b2 = split_blobs(diff, labels, blobs, 25, 1.5 * single, 15)
    assert len(b2) == 3
    assert (lab2 > 0).sum() == (labels > 0).sum()  # every pixel kept
    xy = b2.to_frame()[["x", "y"]].to_numpy()
    for want in ((40, 40), (80, 42)):
        assert np.min(np.hypot(*(xy - want).T)) < 3.0
    # the lone fish is not cut into body and tail, even when tried
    lab3, b3 = split_blobs(diff, labels, blobs, 25, 1.0, 15)
    assert len(b3) == 3


def _fish_mask(heading_deg, kappa, shape=(140, 180), length=40.0, width=8.0):
    """A tapered fish body (thick head) whose spine bends at ``kappa`` rad/px, as a mask.

    The tangent turns by ``-kappa`` per px from the head backwards: for ``kappa > 0`` the
    fish swims along a curve of increasing angle (a turn to the side it is bent to).
    """
    from zf3d.synth import _draw_body, width_profile

    s = np.linspace(0.0, length, 41)
    phi = np.radians(heading_deg) - kappa * s
    d = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    steps = 0.5 * (d[1:] + d[:-1]) * np.diff(s)[:, None]
    pts = -np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    pts += np.array([shape[1] / 2, shape[0] / 2]) - pts.mean(axis=0)
    cov = np.zeros(shape, np.float32)
    _draw_body(cov, pts, 0.5 * width * width_profile(s / length))
    return cov > 0.5


@pytest.mark.parametrize("heading", [0.0, 35.0, 100.0, -150.0, 180.0])
@pytest.mark.parametrize("kappa", [-0.02, 0.0, 0.02])
def test_blob_skew_gives_head_and_bend_gives_turn_side(heading, kappa):
    from zf3d.track2d import shape_head, wrap180

    _, blobs = find_blobs(_fish_mask(heading, kappa), 5)
    assert len(blobs) == 1
    r = blobs.to_frame().iloc[0]
    head = shape_head(np.array([r["angle"]]), np.array([r["skew"]]))[0]
    assert abs(wrap180(head - heading)) < 25.0  # the spine's mean direction, not the head's
    along = abs(wrap180(head - r["angle"])) <= 90.0
    bend = r["bend"] if along else -r["bend"]
    if kappa == 0.0:
        assert abs(bend) < 0.1
    else:  # 40 px at 0.02 rad/px: an arc of 0.8 rad
        assert np.sign(bend) == np.sign(kappa)
        assert 0.4 < abs(bend) < 1.2


def _sparse_contrast(seed, shape=(203, 157)):
    """Blobs and speckle at random rows (odd and even, at the image borders too)."""
    rng = np.random.default_rng(seed)
    diff = np.zeros(shape, np.uint8)
    for _ in range(6):
        cy, cx = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        cv2.ellipse(diff, (int(cx), int(cy)), (int(rng.integers(2, 15)), 3), 30, 0, 360, 90, -1)
    speck = rng.random(shape) < 0.002
    diff[speck] = 60
    return diff


@pytest.mark.parametrize("seed", range(8))
def test_morphology_and_labels_by_row_bands_equal_the_whole_image(seed):
    diff = _sparse_contrast(seed)
    raw = (diff > 25).astype(np.uint8)
    for open_size in (1, 2, 3):
        ref = raw
        if open_size > 1:
            k = np.ones((open_size, open_size), np.uint8)
            ref = cv2.erode(ref, k, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
            ref = cv2.dilate(ref, k, anchor=(open_size - 1, open_size - 1))
        ref = cv2.morphologyEx(ref, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        mask = mask_from_contrast(diff, 25, open_size)
        np.testing.assert_array_equal(mask, ref.astype(bool))
        # min_area 1 keeps every component: the labels are OpenCV's on the whole image
        labels, blobs = find_blobs(mask, 1)
        _, whole = cv2.connectedComponents(ref, connectivity=8, ltype=cv2.CV_32S)
        np.testing.assert_array_equal(labels, whole)
        assert len(blobs) == whole.max() > 0


def test_row_bands_cover_the_rows_with_a_margin():
    mask = np.zeros((40, 5), np.uint8)
    mask[[0, 9, 10, 21, 39], 2] = 1
    bands = row_bands(mask, margin=2)
    # 0 -> 0..2; 9, 10 -> 6..12 (start even); 21 -> 18..23 ... rows 21 +-2 and 39 -2
    assert bands == [(0, 3), (6, 13), (18, 24), (36, 40)]
    assert row_bands(np.zeros((4, 4), np.uint8), 3) == []
    # bands that overlap or touch merge (0..6, 4..16 and 16..27)
    assert row_bands(mask, margin=5) == [(0, 27), (34, 40)]


def test_blob_table_reads_like_a_frame_and_checks_its_columns():
    mask = np.zeros((30, 40), bool)
    mask[5:10, 5:20] = True
    mask[20:25, 30:35] = True
    _, blobs = find_blobs(mask, 5)
    assert len(blobs) == 2 and "skew" in blobs and "nope" not in blobs
    assert isinstance(blobs["x"], np.ndarray) and blobs["area"].tolist() == [75, 25]
    frame = blobs.to_frame()
    assert list(frame.columns) == BLOB_COLUMNS and len(frame) == 2
    moved = blobs.replace(x=[1.0, 2.0], skew=np.nan)
    assert moved["x"].tolist() == [1.0, 2.0] and np.isnan(moved["skew"]).all()
    assert blobs["x"][0] != 1.0  # the original is unchanged
    _, empty = find_blobs(np.zeros((5, 5), bool), 1)
    assert len(empty) == 0 and list(empty.to_frame().columns) == BLOB_COLUMNS
    with pytest.raises(Zf3dError, match="differ in length"):
        BlobTable({"x": [1.0], "y": [1.0, 2.0]})


def _arena_background(rng, shape=(280, 320), wall=None, rect=None) -> np.ndarray:
    """A noisy grey background, with a round wall ``(x, y, r)`` or a rectangular tank."""
    img = np.full(shape, 180.0)
    if wall is not None:
        cv2.circle(img, wall[:2], wall[2], 90, 4)
    if rect is not None:
        cv2.rectangle(img, rect[:2], rect[2:], 90, 4)
    return np.clip(img + rng.normal(0, 3, shape), 0, 255)


@pytest.mark.parametrize("wall", [(150, 130, 100), (170, 140, 125), (140, 150, 80)])
def test_round_arena_is_found_where_its_wall_is(wall):
    bg = _arena_background(np.random.default_rng(1), wall=wall)
    x, y, r = find_round_arena(bg)
    assert np.hypot(x - wall[0], y - wall[1]) < 2.0 and abs(r - wall[2]) < 2.0
    poly = arena_polygon(bg)
    # the outline runs just outside the wall (1 % slack) and stays in the image
    d = np.hypot(poly[:, 0] - x, poly[:, 1] - y)
    inside = (poly[:, 0] > 0) & (poly[:, 0] < 320) & (poly[:, 1] > 0) & (poly[:, 1] < 280)
    np.testing.assert_allclose(d[inside], 1.01 * r, rtol=1e-9)
    assert poly.min() >= 0 and (poly.max(axis=0) <= [320, 280]).all()


def test_no_round_arena_in_a_rectangular_tank_is_an_error_that_says_what_to_do():
    bg = _arena_background(np.random.default_rng(2), rect=(20, 20, 300, 260))
    assert find_round_arena(bg) is None
    assert find_round_arena(_arena_background(np.random.default_rng(3))) is None
    msg = r"exp/experiment.yaml: arena top: .*no round arena.*polygon"
    with pytest.raises(Zf3dError, match=msg):
        arena_polygon(bg, "exp/experiment.yaml: arena top")


@pytest.mark.skipif(not (DATA / "fish100").is_dir(), reason=f"no real data at {DATA}")
def test_round_arena_of_the_fish100_video():
    from zf3d.io.video import FrameSource

    video = DATA / "fish100" / "sampleVideo.mp4"
    x, y, r = find_round_arena(estimate_background(FrameSource(video).sample(30)))
    # the wall of its round arena (measured on the shipped background image, by eye and
    # with the same transform): centre (508, 536), radius 491 px of 1024 x 1024. The wall
    # is a band several px wide, and the transform's circle moves within it with the grey
    # levels: (508.5, 535.5, 490.6) from BGR frames converted to grey, (504, 540, 487.1)
    # from the luma the video is now read as, (514.5, 543, 487.5) from the shipped JPEG.
    assert np.hypot(x - 508, y - 536) < 10 and abs(r - 491) < 5


def test_blob_crops_rebuild_the_label_image_exactly():
    """pack_labels / unpack_labels (labels sent between processes as blob boxes)."""
    from zf3d.detect import find_blobs, pack_labels, unpack_labels

    rng = np.random.default_rng(3)
    mask = np.zeros((120, 160), bool)
    for _ in range(12):  # overlapping boxes, touching and tiny blobs
        x, y = rng.integers(0, 150), rng.integers(0, 110)
        w, h = rng.integers(1, 30), rng.integers(1, 20)
        mask[y : y + h, x : x + w] = True
    mask[rng.random(mask.shape) < 0.02] = True  # specks below min_area are dropped
    labels, blobs = find_blobs(mask, 3)
    assert len(blobs) > 3
    np.testing.assert_array_equal(unpack_labels(pack_labels(labels, blobs)), labels)
    empty, none = find_blobs(np.zeros((10, 10), bool), 3)
    np.testing.assert_array_equal(unpack_labels(pack_labels(empty, none)), empty)


def test_a_reused_label_canvas_rebuilds_every_frame_of_a_stream_exactly():
    from zf3d.detect import LabelCanvas, find_blobs, pack_labels

    rng = np.random.default_rng(4)
    canvas = LabelCanvas()
    for _ in range(6):  # blobs move, appear and vanish: the previous frame's must go
        mask = np.zeros((60, 80), bool)
        for _ in range(rng.integers(0, 6)):
            x, y = rng.integers(0, 70), rng.integers(0, 50)
            mask[y : y + rng.integers(2, 12), x : x + rng.integers(2, 12)] = True
        labels, blobs = find_blobs(mask, 3)
        np.testing.assert_array_equal(canvas.rebuild(pack_labels(labels, blobs)), labels)
    bigger, blobs = find_blobs(np.ones((70, 90), bool), 3)  # another size: a new buffer
    np.testing.assert_array_equal(canvas.rebuild(pack_labels(bigger, blobs)), bigger)

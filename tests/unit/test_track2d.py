"""Tests of zf3d.track2d: motion model, weights, joint assignment, resampling, tracking."""

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from scipy.optimize import linear_sum_assignment

from zf3d.errors import Zf3dError
from zf3d.kernels import label_counts
from zf3d.track2d import (
    DEFAULTS,
    OUTPUT_COLUMNS,
    ParticleTracker,
    assign_blobs,
    blob_scores,
    blob_xy,
    check_fish_count,
    detection_observations,
    ellipse_cover,
    ellipse_points,
    head_direction,
    hypotheses_bruteforce,
    joint_weights,
    lookup_labels,
    params_with_defaults,
    predict,
    predict_step_length,
    split_blob,
    systematic_resample,
    track,
    track_detections,
    track_source,
    unit_disc_points,
    weigh,
    wrap180,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


# ----------------------------------------------------------------------------- motion model


def test_step_length_third_order_model():
    # constant speed, constant acceleration, constant jerk are extrapolated exactly
    assert predict_step_length(np.array([3.0, 3.0, 3.0])) == pytest.approx(3.0)
    assert predict_step_length(np.array([4.0, 3.0, 2.0])) == pytest.approx(5.0)
    s1, s2, s3 = 4.0, 3.0, 3.0
    assert predict_step_length(np.array([s1, s2, s3])) == pytest.approx(
        s1 + (s1 - s2) + 0.5 * (s1 - 2 * s2 + s3)
    )
    # clipped to [0, 1.5 max]
    assert predict_step_length(np.array([0.0, 5.0, 0.0])) == 0.0
    assert predict_step_length(np.array([10.0, 0.0, 0.0])) == pytest.approx(15.0)


def test_motion_model_moments():
    p = params_with_defaults({})
    rng = np.random.default_rng(0)
    n_part = 200_000
    heading = 30.0
    pos0 = np.zeros((1, n_part, 2))
    delta0 = np.full((1, n_part), heading)
    L, turn = np.array([6.0]), np.array([4.0])
    pos, delta = predict(pos0, delta0, L, turn, p, rng)
    # step along the head direction: project on the predicted motion direction
    d = np.radians(heading + turn[0])
    along = pos[0] @ np.array([np.cos(d), np.sin(d)])
    assert along.mean() == pytest.approx(6.0 * np.cos(np.radians(5.5)) ** 0, abs=0.1)
    # std of the step (plus the small isotropic jitter)
    assert along.std() == pytest.approx(np.hypot(p["sigma_v_px"], 0.5), rel=0.03)
    # orientation spread = the double Gaussian's std around delta + theta_t
    mix_std = np.sqrt(
        p["theta_mix"] * p["sigma_theta1_deg"] ** 2
        + (1 - p["theta_mix"]) * p["sigma_theta2_deg"] ** 2
    )
    dd = wrap180(delta[0] - heading - turn[0])
    assert dd.mean() == pytest.approx(0.0, abs=0.05)
    assert dd.std() == pytest.approx(mix_std, rel=0.02)
    # the motion direction has the same spread (large steps: direction of the displacement)
    pos, _ = predict(pos0, delta0, np.array([500.0]), turn, p, rng)
    ang = np.degrees(np.arctan2(pos[0, :, 1], pos[0, :, 0]))
    assert wrap180(ang - heading - turn[0]).std() == pytest.approx(mix_std, rel=0.03)


def test_broad_prior_is_isotropic():
    p = params_with_defaults({})
    rng = np.random.default_rng(1)
    pos0 = np.zeros((2, 50_000, 2))
    pos, _ = predict(
        pos0,
        np.zeros((2, 50_000)),
        np.array([5.0, 5.0]),
        np.zeros(2),
        p,
        rng,
        broad_sigma=np.array([8.0, 8.0]),
        broad_all=np.array([True, False]),
    )
    assert pos[0].mean(axis=0) == pytest.approx([0.0, 0.0], abs=0.15)
    assert pos[0].std(axis=0) == pytest.approx([8.0, 8.0], rel=0.03)
    assert pos[1, :, 0].mean() > 3.0  # the other fish follows its motion model


def test_head_direction_and_wrap():
    assert wrap180(np.array([180.0, -180.0, 190.0, -190.0, 540.0])).tolist() == [
        180.0,
        180.0,
        -170.0,
        170.0,
        180.0,
    ]
    assert head_direction(np.array([10.0]), np.array([-170.0]))[0] == pytest.approx(-170.0)
    assert head_direction(np.array([10.0]), np.array([40.0]))[0] == pytest.approx(10.0)


# ----------------------------------------------------------------------------- weights


def test_weight_matches_bruteforce_pixel_count():
    rng = np.random.default_rng(2)
    h, w = 240, 320
    labels = np.zeros((h, w), np.int32)
    # foreground: two overlapping drawn ellipses and a rectangle
    img = np.zeros((h, w), np.uint8)
    cv2.ellipse(img, (150, 120), (60, 18), 25, 0, 360, 1, -1)
    cv2.ellipse(img, (190, 140), (40, 12), -50, 0, 360, 1, -1)
    img[60:100, 40:120] = 1
    labels[img > 0] = 1
    unit = unit_disc_points(100)
    for _ in range(20):
        cx, cy = rng.uniform([60, 60], [260, 180])
        a, b = rng.uniform(30, 80), rng.uniform(10, 30)
        ang = rng.uniform(-90, 90)
        pts = ellipse_points(np.array([[[cx, cy]]]), a, b, np.array([[ang]]), unit)
        frac = weigh(lookup_labels(labels, pts), np.array([1]))[0, 0]
        ref = np.zeros((h, w), np.uint8)
        cv2.ellipse(ref, ((cx, cy), (a, b), ang), 1, -1)
        inside = ref > 0
        brute = labels[inside].astype(bool).mean()
        assert frac == pytest.approx(brute, abs=0.04)


def test_lookup_outside_image_is_background():
    labels = np.ones((10, 10), np.int32)
    pts = np.array([[-3.0, 4.0], [4.0, 4.0], [4.0, 12.0], [9.4, 9.4]])
    assert lookup_labels(labels, pts).tolist() == [0, 1, 0, 1]


def test_blob_scores_bincount():
    pl = np.array([[[1, 1, 0, 2], [2, 2, 2, 2]], [[0, 0, 0, 0], [1, 0, 0, 0]]])
    S = blob_scores(label_counts(pl, 3), 8)
    np.testing.assert_allclose(S, [[2 / 8, 5 / 8], [1 / 8, 0.0]])
    np.testing.assert_allclose(weigh(pl, np.array([2, 0])), [[0.25, 1.0], [0.0, 0.0]])


# ----------------------------------------------------------------------------- joint assignment


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5, 6])
def test_assignment_equals_bruteforce_hypotheses(m):
    rng = np.random.default_rng(m)
    for _ in range(20):
        S = rng.random((m, m))
        cols, best = hypotheses_bruteforce(S)
        rows, lsa = linear_sum_assignment(S, maximize=True)
        assert S[rows, lsa].sum() == pytest.approx(best)
        np.testing.assert_array_equal(lsa, cols)
        # with unit capacities and a prohibitive extra cost, assign_blobs is the same choice
        got = assign_blobs(S, np.ones(m, int), extra_penalty=10.0, coast_score=-10.0)
        np.testing.assert_array_equal(got, cols)


def test_hypotheses_bruteforce_rejects_large():
    with pytest.raises(Zf3dError):
        hypotheses_bruteforce(np.zeros((7, 7)))


def test_assign_blobs_capacity_and_coasting():
    # two fish on one big blob (capacity 2), a third touches nothing
    S = np.array([[0.9, 0.0], [0.8, 0.1], [0.0, 0.0]])
    out = assign_blobs(S, np.array([2, 1]), coast_score=0.0)
    assert out[0] == 0 and out[1] == 0
    # with capacity 1 the second fish pays the extra-slot penalty: goes to blob 1
    out = assign_blobs(S, np.array([1, 1]), extra_penalty=0.8)
    assert out[0] == 0 and out[1] == 1
    # no blobs at all: everybody coasts
    assert assign_blobs(np.zeros((3, 0)), np.zeros(0, int)).tolist() == [-1, -1, -1]


def test_an_unclaimed_blob_takes_the_spare_fish_of_a_shared_one():
    # Two fish whose particles both sit on blob 0 (one fish's area); blob 1, elsewhere,
    # is touched by no particles. Without the claim bonus both stay on blob 0 (the
    # second pays the 0.3 extra slot and still beats a far blob's ~0); with it the fish
    # that fits blob 0 less well (or touches blob 1 at all) explains blob 1.
    S = np.array([[0.9, 0.0], [0.7, 0.02], [0.0, 0.0]])
    cap = np.array([1, 1])
    assert assign_blobs(S[:2], cap).tolist() == [0, 0]
    assert assign_blobs(S[:2], cap, claim_bonus=np.ones((2, 2))).tolist() == [0, 1]
    # the bonus is the same for every claimed blob: fish that each have a blob keep it
    S2 = np.array([[0.9, 0.1], [0.2, 0.6]])
    claimed = assign_blobs(S2, cap, claim_bonus=np.ones((2, 2)))
    assert claimed.tolist() == assign_blobs(S2, cap).tolist() == [0, 1]
    # no bonus on blob 1 (too small, or out of reach of both fish): nothing moves
    assert assign_blobs(S[:2], cap, claim_bonus=np.array([[1.0, 0.0]] * 2)).tolist() == [0, 0]
    # a claimed blob is not claimed twice: a third fish stays on the blob it fits
    S3 = np.array([[0.9, 0.0], [0.8, 0.0], [0.0, 0.9]])
    got = assign_blobs(S3, np.array([1, 2]), claim_bonus=np.ones((3, 2)))
    assert got.tolist() == [0, 0, 1]


def test_split_blob_two_fish():
    xs = np.r_[np.arange(0, 20), np.arange(30, 50)].astype(float)
    ys = np.zeros_like(xs)
    owner = split_blob(xs, ys, np.array([[8.0, 0.0], [42.0, 0.0]]), [20, 20], [4, 4], [0, 0])
    assert owner.tolist() == [0] * 20 + [1] * 20


def test_ellipse_cover_counts():
    pts = np.array([[0.0, 0.0], [9.0, 0.0], [0.0, 3.0], [30.0, 0.0]])
    c = np.array([[0.0, 0.0], [5.0, 0.0]])
    got = ellipse_cover(pts, c, np.array([20.0, 20.0]), np.array([4.0, 4.0]), np.array([0, 0]))
    assert got.tolist() == [2, 2, 0, 0]


def test_joint_weights_spread_fish_over_merged_blob():
    # two fish side by side (x = 40 and 60) form one blob; both filters start in between
    labels = np.zeros((60, 100), np.int32)
    for cx in (40, 60):
        cv2.ellipse(labels, ((cx, 30), (24.0, 8.0), 90.0), 1, -1)
    rng = np.random.default_rng(1)
    pos = np.array([[45.0, 30.0], [55.0, 30.0]])[:, None, :] + rng.normal(0, 6, (2, 400, 2))
    delta = np.full((2, 400), 90.0) + rng.normal(0, 5, (2, 400))
    a, b = np.array([24.0, 24.0]), np.array([8.0, 8.0])
    pts = ellipse_points(pos, a[:, None], b[:, None], delta, unit_disc_points())
    on = lookup_labels(labels, pts) == 1
    start = np.array([[48.0, 30.0], [52.0, 30.0]])
    w, c, ax = joint_weights(pos, delta, pts, on, a, b, start, np.array([90.0, 90.0]))
    assert w.shape == (2, 400) and np.allclose(w.sum(axis=1), 1.0)
    # each fish settles on its own half instead of both taking the middle
    assert np.abs(c[:, 0] - [40.0, 60.0]).max() < 2.5
    assert np.abs(c[:, 1] - 30.0).max() < 2.5
    assert np.abs(wrap180(2 * (ax - 90.0))).max() < 20.0
    # without the exclusion (overlap value 1) the two fits are not pushed apart as well
    _, c1, _ = joint_weights(pos, delta, pts, on, a, b, start, np.array([90.0, 90.0]), overlap=1.0)
    assert c[1, 0] - c[0, 0] > c1[1, 0] - c1[0, 0]


# ----------------------------------------------------------------------------- resampling


def test_fish_streams_depend_on_the_fish_state_not_its_index():
    from zf3d.track2d import FishStreams

    keys = np.array([[10.0, 20.0, 90.0], [11.0, 20.0, 90.0], [300.5, 7.25, -45.0]])
    a = FishStreams(7, 12, keys)
    b = FishStreams(7, 12, keys[[2, 0, 1]])  # the same fish in another order
    za, zb = a.standard_normal((3, 50, 2)), b.standard_normal((3, 50, 2))
    assert np.array_equal(za[[2, 0, 1]], zb)
    assert np.array_equal(a.random((3, 4))[[2, 0, 1]], b.random((3, 4)))
    # a subset draws what those fish would draw; another frame or root draws differently
    c = FishStreams(7, 12, keys)
    assert np.array_equal(c.subset([2]).standard_normal((1, 50, 2)), za[[2]])
    assert not np.array_equal(
        FishStreams(7, 13, keys).standard_normal((3, 5)),
        FishStreams(7, 12, keys).standard_normal((3, 5)),
    )
    assert not np.array_equal(
        FishStreams(8, 12, keys).standard_normal((3, 5)),
        FishStreams(7, 12, keys).standard_normal((3, 5)),
    )
    # the draws are standard normal / uniform
    many = FishStreams(1, 0, keys).standard_normal((3, 20000))
    assert abs(many.mean()) < 0.03 and abs(many.std() - 1) < 0.03
    with pytest.raises(Zf3dError, match="first axis"):
        a.standard_normal((2, 5))
    # systematic resampling takes the streams as its generator
    idx = systematic_resample(np.ones((3, 10)), FishStreams(1, 0, keys))
    assert idx.shape == (3, 10)


def test_systematic_resample_keeps_distribution():
    rng = np.random.default_rng(3)
    n_part = 1000
    w = rng.random((4, n_part)) ** 4
    vals = rng.normal(size=(4, n_part))
    idx = systematic_resample(w, rng)
    assert idx.shape == (4, n_part)
    wn = w / w.sum(axis=1, keepdims=True)
    for i in range(4):
        counts = np.bincount(idx[i], minlength=n_part)
        assert np.all(np.abs(counts - n_part * wn[i]) < 1.0 + 1e-9)
        assert vals[i, idx[i]].mean() == pytest.approx((wn[i] * vals[i]).sum(), abs=0.02)
    assert systematic_resample(np.array([0.0, 1.0, 0.0]), rng).tolist() == [1, 1, 1]
    with pytest.raises(Zf3dError):
        systematic_resample(np.zeros((2, 3)), rng)


def test_params_defaults_and_errors():
    p = params_with_defaults(None)
    assert p == DEFAULTS
    assert params_with_defaults({"particles": 50})["particles"] == 50
    with pytest.raises(Zf3dError):
        params_with_defaults({"particle": 50})
    with pytest.raises(Zf3dError):
        params_with_defaults({"theta_mix": 2})
    with pytest.raises(Zf3dError, match="per_fish and track2d.chunk_frames"):
        params_with_defaults({"chunk_frames": 100, "per_fish": {0: {"sigma_v_px": 2.0}}})


# ----------------------------------------------------------------------------- tracking


def _fish_positions(n_frames):
    t = np.arange(n_frames, dtype=float)
    a = np.stack([30 + 4.0 * t, 90 + 0 * t], axis=1)  # left to right
    b = np.stack([150 + 0 * t, 95 + 2.5 * (t - 30)], axis=1)  # top to bottom, crosses a
    c = np.stack([80 + 30 * np.cos(t / 8), 170 + 20 * np.sin(t / 8)], axis=1)  # circles
    return np.stack([a, b, c], axis=1)  # (frames, 3, 2)


def _synthetic_video(n_frames=60, seed=0):
    rng = np.random.default_rng(seed)
    gt = _fish_positions(n_frames)
    vel = np.gradient(gt, axis=0)
    ang = np.degrees(np.arctan2(vel[..., 1], vel[..., 0]))
    frames = []
    for f in range(n_frames):
        img = np.full((220, 320), 200, np.uint8)
        for i in range(3):
            (x, y), a = gt[f, i], ang[f, i]
            cv2.ellipse(img, ((x, y), (26.0, 7.0), a), 60, -1, cv2.LINE_AA)
        noise = rng.normal(0, 4, img.shape)
        frames.append(np.clip(img + noise, 0, 255).astype(np.uint8))
    return frames, gt, ang


def test_track_synthetic_crossing():
    frames, gt, gt_ang = _synthetic_video()
    df = track(frames, 3, {"particles": 150}, np.random.default_rng(0))
    assert list(df.columns) == OUTPUT_COLUMNS
    sizes = df.groupby("frame").size()
    assert sizes.index.tolist() == list(range(len(frames))) and (sizes == 3).all()
    assert set(df["id"]) == {0, 1, 2}
    # identity: each gt fish keeps the id it had at frame 0
    pos = df.sort_values(["frame", "id"])[["x", "y"]].to_numpy().reshape(len(frames), 3, 2)
    d0 = np.linalg.norm(pos[0][:, None] - gt[0][None], axis=-1)
    _, ids = linear_sum_assignment(d0.T)  # ids[j] = tracker id of gt fish j
    err = np.linalg.norm(pos[:, ids] - gt, axis=-1)
    nearest = np.linalg.norm(pos[:, :, None] - gt[:, None], axis=-1).argmin(axis=1)
    assert (nearest[-10:] == ids[None]).all()  # no swap after the crossing
    assert err.mean() < 1.5
    assert np.percentile(err, 95) < 5.0
    # the crossing was seen as a merged blob, and head directions follow the motion
    assert (df["n_in_blob"] == 2).any()
    heads = df.sort_values(["frame", "id"])["angle"].to_numpy().reshape(len(frames), 3)[:, ids]
    assert np.median(np.abs(wrap180(heads[5:] - gt_ang[5:]))) < 10.0


def test_detection_ahead_in_a_thread_leaves_the_tracks_unchanged(monkeypatch):
    """Blobs are found a few frames ahead in a thread (zf3d.threads.prefetch) unless
    detection depends on the filter's state (split_blobs without the video's single fish)."""
    import zf3d.track2d as t2d

    frames, _, _ = _synthetic_video()
    ahead = []

    def spy(items, depth):
        ahead.append(depth)
        return t2d_prefetch(items, depth)

    t2d_prefetch = t2d.prefetch
    monkeypatch.setattr(t2d, "prefetch", spy)
    threaded = track(frames, 3, {"particles": 150}, np.random.default_rng(0))
    assert ahead == [t2d.DETECT_AHEAD]
    monkeypatch.setattr(t2d, "prefetch", lambda items, depth: items)
    inline = track(frames, 3, {"particles": 150}, np.random.default_rng(0))
    pd.testing.assert_frame_equal(threaded, inline)

    ahead.clear()
    monkeypatch.setattr(t2d, "prefetch", spy)
    bg = np.median(np.stack(frames[::6]), axis=0)
    track(frames, 3, {"particles": 150, "split_blobs": True}, np.random.default_rng(0), bg)
    assert ahead == [], "split_blobs reads the filter's area estimate: no detection ahead"


def test_detection_in_a_child_process_leaves_the_tracks_unchanged(tmp_path, monkeypatch):
    """A video file's frames are read and detected in a child process
    (zf3d.threads.prefetch_process, labels sent as blob crops): the same tracks, bit for
    bit, as detection in a thread; detect_process false keeps the thread."""
    import zf3d.track2d as t2d
    from zf3d.io.video import FrameSource

    frames, _, _ = _synthetic_video()
    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30, (320, 220), False)
    for f in frames:
        out.write(f)
    out.release()
    calls = []

    def spy(func, args, depth):
        calls.append(func.__name__)
        return t2d_process(func, args, depth)

    t2d_process = t2d.prefetch_process
    monkeypatch.setattr(t2d, "prefetch_process", spy)
    child = t2d.track_source(FrameSource(path), 3, {"particles": 150})
    assert calls == ["detect_frames"]
    thread = t2d.track_source(FrameSource(path), 3, {"particles": 150, "detect_process": False})
    assert calls == ["detect_frames"]
    pd.testing.assert_frame_equal(child, thread)


def test_fish_alone_and_far_score_a_subset_of_their_particles(monkeypatch):
    """A fish alone in its blob and far from the others is scored on FAR_PARTICLES of its
    particles (it restarts from its blob either way); fish that meet are scored on all.
    The crossing video's tracks do not change."""
    import zf3d.track2d as t2d

    frames, _, _ = _synthetic_video()
    far_counts = []
    far_alone = t2d.ParticleTracker._far_alone

    def spy(self, pred):
        far = far_alone(self, pred)
        far_counts.append(int(far.sum()))
        return far

    monkeypatch.setattr(t2d.ParticleTracker, "_far_alone", spy)
    monkeypatch.setattr(t2d, "FAR_PARTICLES", 15)
    subset = track(frames, 3, {"particles": 150}, np.random.default_rng(0))
    counts = np.asarray(far_counts)
    assert (counts > 0).mean() > 0.3 and (counts < 3).any()  # some far, not always all
    monkeypatch.setattr(t2d, "FAR_PARTICLES", 150)  # every fish on all its particles
    full = track(frames, 3, {"particles": 150}, np.random.default_rng(0))
    pd.testing.assert_frame_equal(subset, full)
    # detected points: a fish alone on its point is weighed over all its particles again
    gt = _fish_positions(60)
    rng = np.random.default_rng(1)
    det = pd.DataFrame(
        [(f, x + rng.normal(0, 0.5), y + rng.normal(0, 0.5)) for f in range(60) for x, y in gt[f]],
        columns=["frame", "x", "y"],
    )
    far_counts.clear()
    p = {"detection_size_px": 10.0, "particles": 150}
    full = t2d.track_detections(det, 3, p, shape=(220, 320))
    assert not any(far_counts)
    monkeypatch.setattr(t2d, "FAR_PARTICLES", 15)
    subset = t2d.track_detections(det, 3, p, shape=(220, 320))
    assert sum(far_counts) > 0
    pd.testing.assert_frame_equal(subset, full)


def test_far_alone_needs_distance_a_blob_of_its_own_and_no_coasting():
    from zf3d.track2d import ParticleTracker

    pt = ParticleTracker(3, {}, np.random.default_rng(0))
    pt.a = np.array([40.0, 40.0, 40.0])
    pt.prev_n_in = np.array([1, 1, 1])
    pt.coast_count = np.zeros(3, np.int64)
    pred = np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 40.0]])  # 2 and 3 are 40 px apart
    assert pt._far_alone(pred).tolist() == [True, False, False]
    pt.prev_n_in = np.array([2, 1, 1])
    assert not pt._far_alone(pred)[0]
    pt.prev_n_in[:] = 1
    pt.coast_count[0] = 1
    assert not pt._far_alone(pred)[0]


def test_a_fish_that_swims_out_of_the_image_coasts_inside_it():
    """A fish swims out over the right edge at 5 px/frame: it coasts, and its estimate
    (every particle) stays in the image instead of running on with its velocity."""
    frames = []
    for t in range(40):
        img = np.full((100, 160), 200, np.uint8)
        cv2.ellipse(img, (40 + 5 * t, 50), (10, 3), 0, 0, 360, 40, -1)
        frames.append(img)
    bg = np.full((100, 160), 200.0)
    df = track(frames, 1, {"particles": 100}, np.random.default_rng(0), bg)
    assert df["coasting"].iloc[30:].all()
    assert df["x"].between(0, 159).all() and df["y"].between(0, 99).all(), df["x"].max()


def test_track_no_blobs_and_bad_input():
    frames, _, _ = _synthetic_video(20)
    bg = np.full((220, 320), 200.0, np.float32)
    blank = [np.full((220, 320), 200, np.uint8)] * 3
    df = track(frames[:10] + blank + frames[13:], 3, {}, np.random.default_rng(0), background=bg)
    assert (df.groupby("frame").size() == 3).all()
    assert df[df.frame.between(10, 12)]["coasting"].all()
    assert not df[df.frame == 19]["coasting"].any()
    with pytest.raises(Zf3dError):
        track(blank, 3, {}, np.random.default_rng(0), background=bg)
    with pytest.raises(Zf3dError):
        track(frames, 0, {}, np.random.default_rng(0), background=bg)
    with pytest.raises(Zf3dError):
        track([np.zeros((220, 320, 3), np.uint8)], 3, {}, np.random.default_rng(0), background=bg)


@pytest.mark.skipif(not (DATA / "fasttrack").is_dir(), reason=f"no real data at {DATA}")
def test_fasttrack_real_data():
    from zf3d.io.video import FrameSource

    src = FrameSource(DATA / "fasttrack" / "images")
    df = track_source(src, 14, {})
    assert (df.groupby("frame").size() == 14).all()
    assert df["frame"].nunique() == 200
    ref = pd.read_csv(DATA / "fasttrack" / "tracking.txt", sep="\t")
    within, pairs, head_err = [], [], []
    for f, g in ref.groupby("imageNumber"):
        e = df[df.frame == f]
        d = np.linalg.norm(
            e[["x", "y"]].to_numpy()[:, None] - g[["xBody", "yBody"]].to_numpy()[None], axis=-1
        )
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < 5.0
        pairs += [(e.id.iloc[i], g.id.iloc[j]) for i, j, o in zip(r, c, ok, strict=True) if o]
        if len(g) == 14:
            within.append(ok.mean())
        ref_head = np.degrees(np.arctan2(g.yHead - g.yTail, g.xHead - g.xTail).to_numpy())
        head_err += list(wrap180(e.angle.to_numpy()[r[ok]] - ref_head[c[ok]]))
    assert np.mean(within) >= 0.9
    # head / tail: the reference's tail -> head direction (measured 0.993 over 8 seeds)
    assert np.mean(np.abs(head_err) < 90.0) >= 0.97
    # identity: share of matched points whose reference id is their tracker id's majority
    p = pd.DataFrame(pairs, columns=["tid", "rid"])
    major = p.groupby("tid")["rid"].agg(lambda s: s.value_counts().index[0])
    assert (p["rid"] == p["tid"].map(major)).mean() >= 0.7  # measured 0.84 (seed 0)
    # identity as the benchmark scores it: reference gaps and crossing partners left out
    # (docs/benchmarks.md; measured IDF1 0.969 and 2 switches, seed 0; with the partners
    # kept 0.958 and 6)
    from zf3d.evaluate import crossing_partners, evaluate

    gt = ref.rename(columns={"xBody": "x", "yBody": "y", "imageNumber": "frame"})
    gt = gt.loc[~crossing_partners(gt, 20.0), ["frame", "id", "x", "y"]]
    m = evaluate(df[["frame", "id", "x", "y"]], gt, 5.0, "gt", 14)
    assert m["idf1"] >= 0.96 and m["num_switches"] <= 4


# ----------------------------------------------------------------------------- detections


def test_detection_observations_keep_close_points_apart():
    det = pd.DataFrame(
        {"frame": [0, 0, 0, 2], "x": [20.0, 27.0, 60.0, 40.0], "y": [30.0, 30.0, 30.0, 10.0]}
    )
    det["occluded"] = [0, 0, 1, 0]
    obs = list(detection_observations(det, (50, 80), 12.0))
    assert len(obs) == 3  # frames 0..2; frame 1 has no detection
    labels, blobs = obs[0]
    assert len(blobs) == 3 and (np.unique(labels[labels > 0]) == [1, 2, 3]).all()
    np.testing.assert_allclose(blob_xy(blobs), det[["x", "y"]].to_numpy()[:3])
    # overlapping discs are shared by nearest point; the occluded one has twice the area
    a = np.asarray(blobs["area"])
    assert a[0] < np.pi * 36 and abs(a[2] / (np.pi * 72) - 1) < 0.15
    assert len(obs[1][1]) == 0 and (obs[1][0] == 0).all()


def test_track_detections_keeps_identities_through_a_crossing():
    gt = _fish_positions(60)
    rng = np.random.default_rng(1)
    rows = [
        (f, x + rng.normal(0, 0.5), y + rng.normal(0, 0.5))
        for f in range(60)
        for i, (x, y) in enumerate(gt[f])
        if not (f == 40 and i == 2)  # one missed detection
    ]
    det = pd.DataFrame(rows, columns=["frame", "x", "y"])
    df = track_detections(det, 3, {"detection_size_px": 10.0}, shape=(220, 320))
    assert (df.groupby("frame").size() == 3).all() and df["frame"].nunique() == 60
    pos = df.sort_values(["frame", "id"])[["x", "y"]].to_numpy().reshape(60, 3, 2)
    _, ids = linear_sum_assignment(np.linalg.norm(pos[0][:, None] - gt[0][None], axis=-1).T)
    err = np.linalg.norm(pos[:, ids] - gt, axis=-1)
    assert np.median(err) < 1.0 and np.percentile(err, 95) < 4.0  # no swap at the crossing
    with pytest.raises(Zf3dError, match="empty"):
        track_detections(det.iloc[:0], 3, {})


def test_track_detections_smooths_noisy_points_and_heads_along_the_motion():
    # one fish on a diagonal line, 2 px/frame at 45 deg, points with 1.5 px noise
    n = 120
    truth = np.stack([40.0 + np.arange(n) * np.sqrt(2), 30.0 + np.arange(n) * np.sqrt(2)], 1)
    pts = truth + np.random.default_rng(3).normal(0.0, 1.5, truth.shape)
    det = pd.DataFrame({"frame": np.arange(n), "x": pts[:, 0], "y": pts[:, 1]})
    df = track_detections(det, 1, {"detection_sigma_px": 1.5}, shape=(240, 240))
    est = df.sort_values("frame")[["x", "y"]].to_numpy()
    late = slice(10, None)  # after the motion model has a history
    err_est = np.sqrt(((est[late] - truth[late]) ** 2).sum(-1).mean())
    err_det = np.sqrt(((pts[late] - truth[late]) ** 2).sum(-1).mean())
    # the posterior mean, not the point: measured 1.74 against 2.10 px RMS (snapping to
    # the point gave 2.10, i.e. no smoothing)
    assert err_est < 0.9 * err_det
    # a disc has no axis: the heading is the motion's (45 deg), not the disc's 0 or 180;
    # measured median error 7 deg
    heading = df.sort_values("frame")["angle"].to_numpy()[late]
    assert np.median(np.abs(heading - 45.0)) < 15.0


def test_a_fish_out_of_a_merge_keeps_its_motion_history():
    # two fish swimming side by side to the right (2.5 px/frame), seen as one occluded
    # detection (standing for both) for frames 20-31, then apart again
    n = 60
    rows = []
    for f in range(n):
        x = 30.0 + 2.5 * f
        if 20 <= f < 32:
            rows.append((f, x, 60.0, 1))
        else:
            rows += [(f, x, 52.0, 0), (f, x, 68.0, 0)]
    det = pd.DataFrame(rows, columns=["frame", "x", "y", "occluded"])
    p = params_with_defaults({"detection_size_px": 10.0})
    tracker = ParticleTracker(2, p, np.random.default_rng(0), point_sigma=1.0)
    for f, (labels, blobs) in enumerate(detection_observations(det, (120, 260), 10.0)):
        out = tracker.update(labels, blobs, f)
        if f == 32:  # the first frame apart: the steps estimated in the merge are kept
            assert (tracker.hist_len == ParticleTracker.HIST).all()
            assert (tracker.since_rejoin == 0).all()
    # and they predict the fish moving on: at the end both are on their own lane, moving
    assert sorted(np.round(out["y"])) == [52.0, 68.0]
    steps = np.linalg.norm(np.diff(tracker.pos_hist[:, ::-1], axis=1), axis=-1)
    assert np.all(np.abs(steps - 2.5) < 1.0)


def _circling_video(folder, n=200):
    """Three fish on one circle (never merging), written as PNGs; truth (n, 3, 2), px."""
    t = np.arange(n)[:, None] / 15.0 + 2 * np.pi * np.arange(3)[None] / 3
    gt = np.stack([160 + 90 * np.cos(t), 110 + 70 * np.sin(t)], axis=-1)
    rng = np.random.default_rng(0)
    for f in range(n):
        img = np.full((220, 320), 200, np.uint8)
        for i in range(3):
            heading = np.degrees(t[f, i]) + 90.0
            cv2.ellipse(img, (tuple(gt[f, i]), (26.0, 7.0), heading), 60, -1, cv2.LINE_AA)
        img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"f{f:04d}.png"), img)
    return gt


def test_chunked_tracking_keeps_ids_across_chunks(tmp_path):
    from zf3d.io.video import FrameSource

    n = 200
    gt = _circling_video(tmp_path, n)
    src = FrameSource(tmp_path)
    first = next(src.frames(70, 71))
    assert np.array_equal(first, cv2.imread(str(tmp_path / "f0070.png"), cv2.IMREAD_GRAYSCALE))
    df = track_source(src, 3, {"particles": 100, "chunk_frames": 60, "workers": 2})
    assert len(df) == 3 * n and (df.groupby("frame").size() == 3).all()
    pos = df.sort_values(["frame", "id"])[["x", "y"]].to_numpy().reshape(n, 3, 2)
    _, ids = linear_sum_assignment(np.linalg.norm(pos[0][:, None] - gt[0][None], axis=-1).T)
    err = np.linalg.norm(pos[:, ids] - gt, axis=-1)
    assert np.percentile(err, 99) < 2.0  # the same fish keeps its id through every chunk
    # the chunk's filter, started afresh, converges to the one-pass run in the overlap:
    # the joined table is the one-pass table
    one = track_source(src, 3, {"particles": 100})
    cols = ["frame", "id", "x", "y", "major", "minor", "angle", "n_in_blob"]
    pd.testing.assert_frame_equal(df[cols], one[cols])


def test_fit_motion_two_passes_use_the_fitted_parameters(tmp_path, caplog):
    import logging

    from zf3d.io.video import FrameSource

    _circling_video(tmp_path, 200)
    with caplog.at_level(logging.INFO, logger="zf3d.track2d"):
        df = track_source(FrameSource(tmp_path), 3, {"particles": 60, "fit_motion": True})
    assert (df.groupby("frame").size() == 3).all()
    fitted = [r for r in caplog.records if "fitted on the first pass" in r.getMessage()]
    assert len(fitted) == 1
    # the second pass ran with the fitted step spread (the fish here move 6 px per frame
    # along a smooth circle: nothing like the paper's sigma_v of 3.885 px)
    sigma_v = fitted[0].args[1]["sigma_v_px"]
    assert 0 < sigma_v < DEFAULTS["sigma_v_px"]


def test_turn_prediction_ignores_head_tail_flips():
    from zf3d.track2d import motion_means

    steps = np.full((3, 3), 2.0)
    ang = np.array([[30.0, 10.0], [170.0, -10.0], [-100.0, 85.0]])  # turn, flip, flip
    _, turn = motion_means(steps, ang, "hybrid", 0.5)
    np.testing.assert_allclose(turn, [10.0, 0.0, 0.0])


def test_turn_side_comes_from_the_body_bend():
    from zf3d.track2d import BEND_MIN, motion_means

    steps = np.full((4, 3), 2.0)
    ang = np.array([[30.0, 10.0], [30.0, 10.0], [30.0, 10.0], [30.0, 10.0]])  # change +20
    bend = np.array([0.5, -0.5, 0.5 * BEND_MIN, np.nan])  # left, right, straight, unknown
    _, turn = motion_means(steps, ang, "hybrid", 0.5, bend)
    # eq. (6): magnitude d |change|, side of the bend; straight: no turn; unknown: the change
    np.testing.assert_allclose(turn, [10.0, -10.0, 0.0, 10.0])
    _, turn = motion_means(steps, ang, "uniform", 0.5, bend)
    np.testing.assert_allclose(turn, 0.0)


def test_motion_parameters_per_fish():
    from zf3d.track2d import ParticleTracker, predict

    rng = np.random.default_rng(0)
    pos = np.zeros((2, 4000, 2))
    delta = np.zeros((2, 4000))
    p = params_with_defaults({"per_fish": {1: {"sigma_v_px": 5.0}}, "sigma_v_px": 0.5})
    tracker = ParticleTracker(2, p, rng)
    np.testing.assert_allclose(tracker.motion["sigma_v_px"], [0.5, 5.0])
    np.testing.assert_allclose(tracker.motion["turn_decay"], p["turn_decay"])
    new, _ = predict(pos, delta, np.full(2, 10.0), np.zeros(2), {**p, **tracker.motion}, rng)
    along = new[..., 0].std(axis=1)  # heading 0: the step spread shows along x
    assert abs(along[0] - np.hypot(0.5, 0.5)) < 0.1  # sigma_v and the 0.5 px jitter
    assert abs(along[1] - np.hypot(5.0, 0.5)) < 0.3
    with pytest.raises(Zf3dError, match="per_fish"):
        params_with_defaults({"per_fish": {0: {"speed": 3}}})


def test_track_detections_refuses_coordinates_beyond_any_image():
    # without an image size the label image spans the detections: x = 1e6 px is a mix-up
    det = pd.DataFrame({"frame": [0, 1], "x": [10.0, 1e6], "y": [10.0, 12.0]})
    with pytest.raises(Zf3dError, match="beyond any camera image"):
        track_detections(det, 1, {})


def test_chunk_spans_overlap_and_absorb_a_short_tail():
    from zf3d.track2d import chunk_spans

    o = 300  # the default overlap
    assert chunk_spans(4 * o, o) == [(0, 2 * o), (o, 3 * o), (2 * o, 4 * o)]
    # a tail shorter than half a chunk joins the last chunk
    assert chunk_spans(9 * o + o // 2, 4 * o) == [(0, 5 * o), (4 * o, 9 * o + o // 2)]
    # no chunk lies wholly inside the previous one's overlap
    for n in range(o + 1, 12 * o, 7):
        spans = chunk_spans(n, o)
        assert all(s1 < e0 < e1 for (_, e0), (s1, e1) in zip(spans[:-1], spans[1:], strict=True))
        assert spans[0][0] == 0 and spans[-1][1] == n
    assert chunk_spans(100, 0) == [(0, 100)] and chunk_spans(o + 50, 50) == [(0, o + 50)]


def test_single_fish_from_frames_where_every_fish_is_alone():
    from zf3d.track2d import single_fish

    def blobs(areas, major=30.0, minor=8.0):
        return pd.DataFrame({"area": areas, "major": major, "minor": minor})

    # 3 fish: frames with 3 blobs give the single fish; a merged frame (2 blobs) is ignored
    frames = [blobs([200.0, 210.0, 190.0]), blobs([400.0, 200.0], major=50.0), blobs([205.0] * 3)]
    assert single_fish(frames, 3) == {"area": 205.0, "major": 30.0, "minor": 8.0}
    # no frame shows every fish alone: the frames with the most blobs (here 2 of them)
    merged = [blobs([400.0, 200.0, 180.0], major=40.0), blobs([610.0]), blobs([220.0, 190.0])]
    assert single_fish(merged, 4) == {"area": 200.0, "major": 40.0, "minor": 8.0}
    # too few fish declared: the most blobs, not the declared count, give the single fish
    assert single_fish(frames, 1)["area"] == 205.0
    assert single_fish([blobs([]), blobs([])], 3) is None


def test_fish_count_more_fish_is_an_error_fewer_a_warning(caplog):
    # 8 fish: merges make fewer blobs, never more
    seen = np.r_[np.full(40, 8), np.full(60, 6), [9]]
    check_fish_count(seen, 8)
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    with pytest.raises(Zf3dError, match="set fish: 6 there"):
        check_fish_count(seen, 5)
    # declared 12, never more than 9 apart: a warning that names the count to set
    check_fish_count(seen, 12)
    (w,) = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert "at most 9 fish-sized blobs" in w and "set fish: 9" in w and "3 identities" in w

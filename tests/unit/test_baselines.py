"""Baseline trackers (zf3d.baselines) and the track2d motion_model switch."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from zf3d.baselines import detect_source, hungarian_nn
from zf3d.errors import Zf3dError
from zf3d.evaluate import evaluate
from zf3d.track2d import OUTPUT_COLUMNS, motion_means, params_with_defaults, track


def _truth(n_frames=40):
    """Four dots moving in straight lines, far apart (px)."""
    t = np.arange(n_frames)[:, None]
    start = np.array([[40.0, 40.0], [40.0, 160.0], [260.0, 40.0], [260.0, 160.0]])
    vel = np.array([[2.0, 0.5], [1.5, -0.5], [-2.0, 0.7], [-1.0, -1.0]])
    return start[None] + t[..., None] * vel[None]  # (T, 4, 2)


class _Frames:
    """A minimal FrameSource: dark ellipses drawn on a bright background."""

    def __init__(self, truth):
        self.truth = truth
        self.path = "synthetic"

    def _frame(self, t):
        img = np.full((220, 320), 200, np.uint8)
        for x, y in self.truth[t]:
            cv2.ellipse(img, (round(x), round(y)), (7, 3), 20.0, 0, 360, 40, -1)
        return img

    def __len__(self):
        return len(self.truth)

    def __iter__(self):
        return (self._frame(t) for t in range(len(self.truth)))

    def sample(self, n):
        idx = np.unique(np.linspace(0, len(self.truth) - 1, min(n, len(self.truth))).astype(int))
        return np.stack([self._frame(int(i)) for i in idx])


def _gt(truth):
    T, n, _ = truth.shape
    return pd.DataFrame(
        {
            "frame": np.repeat(np.arange(T), n),
            "id": np.tile(np.arange(n), T),
            "x": truth[..., 0].ravel(),
            "y": truth[..., 1].ravel(),
        }
    )


def test_hungarian_nn_links_drawn_scene_perfectly():
    truth = _truth()
    df = hungarian_nn(detect_source(_Frames(truth), {}), 4, 15.0)
    assert list(df.columns) == OUTPUT_COLUMNS
    assert (df.groupby("frame").size() == 4).all()
    assert df["frame"].nunique() == len(truth)
    assert sorted(df["id"].unique()) == [0, 1, 2, 3]
    assert not df["coasting"].any()
    m = evaluate(df, _gt(truth), 2.0)
    assert m["mota"] == 1.0 and m["idf1"] == 1.0 and m["num_switches"] == 0


def test_hungarian_nn_coasts_and_refills_lost_identity():
    # fish 1 vanishes in frames 2-3 and comes back far away; a new id is never created
    blobs = [
        pd.DataFrame({"x": [0.0, 100.0], "y": [0.0, 0.0]}),
        pd.DataFrame({"x": [1.0, 101.0], "y": [0.0, 0.0]}),
        pd.DataFrame({"x": [2.0], "y": [0.0]}),
        pd.DataFrame({"x": [3.0], "y": [0.0]}),
        pd.DataFrame({"x": [4.0, 150.0], "y": [0.0, 50.0]}),
    ]
    df = hungarian_nn(blobs, 2, 5.0)
    assert (df.groupby("frame").size() == 2).all()
    f1 = df[df["id"] == 1].set_index("frame")
    assert f1.loc[[2, 3], "coasting"].all()
    assert np.allclose(f1.loc[[2, 3], "x"], 101.0)  # coasts at its last position
    assert not f1.loc[4, "coasting"] and f1.loc[4, "x"] == 150.0  # refilled
    assert np.allclose(df[df["id"] == 0]["x"], [0, 1, 2, 3, 4])


def test_hungarian_nn_identities_appear_and_errors():
    blobs = [
        pd.DataFrame({"x": [0.0], "y": [0.0]}),
        pd.DataFrame({"x": [1.0, 50.0], "y": [0.0, 0.0]}),
    ]
    df = hungarian_nn(blobs, 3, 5.0)
    assert df.groupby("frame").size().tolist() == [1, 2]
    with pytest.raises(Zf3dError):
        hungarian_nn(blobs, 0, 5.0)
    with pytest.raises(Zf3dError):
        hungarian_nn(blobs, 2, 0.0)
    with pytest.raises(Zf3dError):
        hungarian_nn([pd.DataFrame({"x": [], "y": []})], 2, 5.0)


def test_motion_model_uniform_is_constant_velocity():
    steps = np.array([[3.0, 2.0, 1.0]])  # accelerating, most recent first, px/frame
    ang = np.array([[30.0, 10.0]])  # turning, most recent first, deg
    step_h, turn_h = motion_means(steps, ang, "hybrid", 0.5)
    step_u, turn_u = motion_means(steps, ang, "uniform", 0.5)
    assert step_h[0] == pytest.approx(4.0)  # 3 + 1 + 0, eq. (4)
    assert turn_h[0] == pytest.approx(10.0)  # 0.5 * 20, eq. (6)
    assert step_u[0] == 3.0 and turn_u[0] == 0.0
    with pytest.raises(Zf3dError):
        motion_means(steps, ang, "ballistic", 0.5)


def test_motion_model_parameter():
    assert params_with_defaults({})["motion_model"] == "hybrid"
    assert params_with_defaults({"motion_model": "uniform"})["motion_model"] == "uniform"
    with pytest.raises(Zf3dError):
        params_with_defaults({"motion_model": "ballistic"})
    truth = _truth(30)
    src = _Frames(truth)
    frames = list(src)
    bg = np.full((220, 320), 200, np.float32)
    out = {}
    for model in ("hybrid", "uniform"):
        out[model] = track(
            frames,
            4,
            {"particles": 50, "polarity": "dark", "motion_model": model},
            np.random.default_rng(0),
            background=bg,
        )
        assert (out[model].groupby("frame").size() == 4).all()
        assert evaluate(out[model], _gt(truth), 2.0)["idf1"] == 1.0

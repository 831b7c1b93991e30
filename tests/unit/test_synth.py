"""Tests of zf3d.synth: the synthetic experiment generator."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from zf3d import synth
from zf3d.errors import Zf3dError
from zf3d.io.calibration import read_calibration
from zf3d.io.experiment import load_experiment, load_yaml

SMALL = dict(fish=3, frames=30, n_boards=4, image_size=(320, 256))


@pytest.fixture(scope="module")
def stereo(tmp_path_factory):
    return synth.make_experiment(tmp_path_factory.mktemp("s") / "exp", seed=7, **SMALL)


@pytest.fixture(scope="module")
def mono(tmp_path_factory):
    return synth.make_experiment(tmp_path_factory.mktemp("m") / "exp", mono=True, seed=7, **SMALL)


def _first_frame(path):
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read()
    cap.release()
    assert ok
    return frame


def test_files_and_experiment_yaml(stereo):
    for rel in [
        "experiment.yaml",
        "videos/top.mp4",
        "videos/front.mp4",
        "gt/tracks3d.csv",
        "gt/tracks2d/top.csv",
        "gt/tracks2d/front.csv",
        "gt/cameras.yaml",
    ]:
        assert (stereo / rel).is_file(), rel
    for view in ("top", "front"):
        names = sorted(p.name for p in (stereo / "calib" / view).glob("board_*.png"))
        assert names == [f"board_{i:02d}.png" for i in range(4)]
        # Plus single-view boards whose stems no other view shares.
        solo = {p.stem for p in (stereo / "calib" / view).glob("solo_*.png")}
        assert len(solo) == 4
        other = "front" if view == "top" else "top"
        assert not solo & {p.stem for p in (stereo / "calib" / other).glob("*.png")}
    exp = load_experiment(stereo)
    assert exp.fish == 3 and exp.views == ["top", "front"] and exp.fps == 30.0
    assert exp.board() == {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20}
    assert exp.config["notes"] == "zf3d synth seed=7"
    assert not list(stereo.parent.glob(".*tmp*")), "temporary folder left behind"
    cap = cv2.VideoCapture(str(stereo / "videos" / "top.mp4"))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 30


def test_mono(mono):
    exp = load_experiment(mono)
    assert exp.views == ["top"]
    assert not (mono / "videos" / "front.mp4").exists()
    assert not (mono / "calib" / "front").exists()
    assert len(list((mono / "calib" / "top").glob("*.png"))) == 4
    assert read_calibration(mono / "gt" / "cameras.yaml").names == ["top"]


def test_gt_tables(stereo):
    t3 = pd.read_csv(stereo / "gt" / "tracks3d.csv")
    assert list(t3.columns) == ["frame", "id", "x", "y", "z"]
    assert len(t3) == 90
    assert sorted(t3["frame"].unique()) == list(range(30))
    assert (t3.groupby("frame")["id"].apply(sorted).map(list) == pd.Series([[0, 1, 2]] * 30)).all()
    for view in ("top", "front"):
        t2 = pd.read_csv(stereo / "gt" / "tracks2d" / f"{view}.csv")
        assert list(t2.columns) == ["frame", "id", "x", "y", "angle"]
        assert len(t2) == 90
        assert t2["angle"].between(-180, 180).all() and (t2["angle"] > -180).all()
        assert t2[["x", "y"]].notna().all().all()


def test_tracks2d_is_projection_of_tracks3d(stereo):
    group, t3 = synth.load_truth(stereo)
    X = t3[["x", "y", "z"]].to_numpy()
    for cam in group.cameras:
        t2 = pd.read_csv(stereo / "gt" / "tracks2d" / f"{cam.name}.csv")
        assert (t2[["frame", "id"]].to_numpy() == t3[["frame", "id"]].to_numpy()).all()
        err = np.linalg.norm(cam.project(X) - t2[["x", "y"]].to_numpy(), axis=1)
        assert err.max() < 1e-3
        w, h = cam.image_size
        assert (t2["x"].between(0, w - 1) & t2["y"].between(0, h - 1)).all()


def test_fish_stay_in_tank(stereo):
    _, t3 = synth.load_truth(stereo)
    R, t = synth.load_tank_pose(stereo)
    tank = (t3[["x", "y", "z"]].to_numpy() - t) @ R  # R.T @ (X - t)
    assert (tank > 2.0).all()
    assert (tank < np.array(synth.TANK_MM) - 2.0).all()
    # Smooth: no teleporting (< 200 mm/s between frames).
    steps = np.linalg.norm(np.diff(tank.reshape(30, 3, 3), axis=0), axis=-1)
    assert steps.max() < 200 / 30


def test_bodies_inside_tank_long_run():
    bodies = synth.simulate_fish(np.random.default_rng(1), 6, 600, 30.0)
    r = bodies.radius[None, :, :, None]
    T = np.array(synth.TANK_MM)
    assert (bodies.spine - r >= -1e-9).all()
    assert (bodies.spine + r <= T + 1e-9).all()
    assert 27 <= bodies.length.min() and bodies.length.max() <= 37
    speed = np.linalg.norm(np.diff(bodies.centre, axis=0), axis=-1) * 30.0
    assert 20 < np.median(speed) < 90 and speed.max() < 250


def test_determinism(tmp_path, stereo):
    a = synth.make_experiment(tmp_path / "a", seed=7, **SMALL)
    b = synth.make_experiment(tmp_path / "b", seed=8, **SMALL)
    t_ref = (stereo / "gt" / "tracks3d.csv").read_bytes()
    assert (a / "gt" / "tracks3d.csv").read_bytes() == t_ref
    assert (b / "gt" / "tracks3d.csv").read_bytes() != t_ref
    for view in ("top", "front"):
        f_ref = _first_frame(stereo / "videos" / f"{view}.mp4")
        assert np.array_equal(_first_frame(a / "videos" / f"{view}.mp4"), f_ref)
        assert not np.array_equal(_first_frame(b / "videos" / f"{view}.mp4"), f_ref)
        img = cv2.imread(str(stereo / "calib" / view / "board_00.png"))
        assert np.array_equal(cv2.imread(str(a / "calib" / view / "board_00.png")), img)


@pytest.mark.parametrize("which", ["stereo", "mono"])
def test_boards_detected(which, request):
    root = request.getfixturevalue(which)
    for path in sorted((root / "calib").glob("*/*.png")):
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        ok, corners = cv2.findChessboardCornersSB(img, (9, 6))
        assert ok and len(corners) == 54, path


@pytest.mark.parametrize("mono_", [False, True])
def test_board_rendering_is_exact(mono_):
    """Detected corners match the true projection, in the order of board_object_points()."""
    group, R, t = synth.scene_cameras((640, 512), mono_)
    rng = np.random.default_rng(3)
    grids = {c.name: synth._normalised_grid(c, 2) for c in group.cameras}
    obj = synth.board_object_points()
    for _ in range(2):
        while True:
            R_t, o_t = synth._board_pose(rng, not mono_)
            R_w, o_w = R @ R_t, R @ o_t + t
            if synth._pose_ok(group.cameras, R_w, o_w, 60.0):
                break
        for cam in group.cameras:
            img = synth.render_board(cam, R_w, o_w, grids[cam.name], rng)
            ok, corners = cv2.findChessboardCornersSB(img, (9, 6))
            assert ok
            err = np.linalg.norm(corners.reshape(-1, 2) - cam.project(obj @ R_w.T + o_w), axis=1)
            assert np.mean(err) < 0.25 and np.max(err) < 0.8, (cam.name, err.max())


def test_silhouette_centroid_matches_gt(tmp_path):
    root = synth.make_experiment(
        tmp_path / "one", fish=1, frames=20, n_boards=0, image_size=(640, 512), seed=3
    )
    for view in ("top", "front"):
        t2 = pd.read_csv(root / "gt" / "tracks2d" / f"{view}.csv")
        cap = cv2.VideoCapture(str(root / "videos" / f"{view}.mp4"))
        errs = []
        for f in range(20):
            ok, img = cap.read()
            assert ok
            ys, xs = np.nonzero(img[..., 0] < 130)
            assert 20 < len(xs) < 3000
            c = np.array([xs.mean(), ys.mean()])
            errs.append(np.linalg.norm(c - t2.loc[f, ["x", "y"]].to_numpy(float)))
        cap.release()
        assert np.median(errs) < 0.7, (view, np.median(errs))


def test_cameras_yaml_has_tank(stereo):
    d = load_yaml(stereo / "gt" / "cameras.yaml")
    R = np.array(d["tank"]["R"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    group = read_calibration(stereo / "gt" / "cameras.yaml")
    assert group.names == ["top", "front"]
    assert np.allclose(group["top"].R, np.eye(3)) and np.allclose(group["top"].t, 0)
    assert not np.allclose(group["top"].K, group["front"].K)


def test_refuses_existing_experiment(stereo, tmp_path):
    with pytest.raises(Zf3dError, match="delete it or pick another folder"):
        synth.make_experiment(stereo, **SMALL)
    # An empty folder is fine.
    (tmp_path / "empty").mkdir()
    synth.make_experiment(tmp_path / "empty", fish=1, frames=2, n_boards=0, image_size=(320, 256))
    assert (tmp_path / "empty" / "experiment.yaml").is_file()


@pytest.mark.parametrize(
    "kwargs",
    [dict(fish=0, frames=5), dict(fish=2, frames=0), dict(fish=1, frames=5, image_size=(64, 48))],
)
def test_bad_arguments(tmp_path, kwargs):
    with pytest.raises(Zf3dError):
        synth.make_experiment(tmp_path / "x", **kwargs)
    assert not (tmp_path / "x").exists()


def test_failure_leaves_nothing(tmp_path, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(synth, "render_fish_frame", boom)
    with pytest.raises(RuntimeError):
        synth.make_experiment(tmp_path / "x", fish=1, frames=2, n_boards=0, image_size=(320, 256))
    assert list(tmp_path.iterdir()) == []

"""Tests of zf3d.calibrate: real board images, synthetic ground truth, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from zf3d.calibrate import (
    CalibrationResult,
    board_object_points,
    calibrate,
    detect_board,
    qc_figure,
)
from zf3d.errors import Zf3dError
from zf3d.io.calibration import read_calibration, write_calibration
from zf3d.io.experiment import load_experiment

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
STEREO = DATA / "opencv_stereo"
ANIPOSE = DATA / "anipose_4cam"
CHECKER_9x6_1MM = {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 1}
ANIPOSE_BOARD = {
    "type": "charuco",
    "cols": 8,
    "rows": 11,
    "square_mm": 24,
    "marker_mm": 18.75,
    "dictionary": "DICT_4X4_1000",
}


def _make_exp(root: Path, views: list[str], board: dict) -> Path:
    """An experiment directory with empty detections (load_experiment needs an input)."""
    (root / "detections").mkdir(parents=True, exist_ok=True)
    for v in views:
        (root / "detections" / f"{v}.csv").write_text("frame,x,y\n")
        (root / "calib" / v).mkdir(parents=True, exist_ok=True)
    cfg = {"fish": 1, "views": views, "board": board}
    (root / "experiment.yaml").write_text(yaml.safe_dump(cfg))
    return root


def _rot_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def stereo_result(tmp_path_factory) -> CalibrationResult:
    if not STEREO.is_dir():
        pytest.skip(f"real data not available: {STEREO} (see ../shared/data/README.md)")
    root = _make_exp(tmp_path_factory.mktemp("stereo") / "exp", ["left", "right"], CHECKER_9x6_1MM)
    for side in ("left", "right"):
        for f in sorted(STEREO.glob(f"{side}*.jpg")):
            (root / "calib" / side / f"{f.stem[len(side) :]}.jpg").symlink_to(f)
    return calibrate(load_experiment(root), {})


# -- boards ---------------------------------------------------------------------------------
def test_board_object_points_checkerboard():
    pts = board_object_points({"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20})
    assert pts.shape == (54, 3)
    np.testing.assert_allclose(pts[1], [20, 0, 0])
    np.testing.assert_allclose(pts[9], [0, 20, 0])
    np.testing.assert_allclose(pts[-1], [160, 100, 0])
    assert (pts[:, 2] == 0).all()


def test_board_object_points_charuco():
    pts = board_object_points(ANIPOSE_BOARD)
    assert pts.shape == (7 * 10, 3)
    assert np.isclose(np.diff(np.sort(np.unique(pts[:, 0]))).min(), 24)


def test_bad_board_type():
    with pytest.raises(Zf3dError, match="board type"):
        board_object_points({"type": "circles", "cols": 4, "rows": 4, "square_mm": 1})


def test_detect_board_real_image():
    if not STEREO.is_dir():
        pytest.skip(f"real data not available: {STEREO}")
    gray = cv2.imread(str(STEREO / "left01.jpg"), cv2.IMREAD_GRAYSCALE)
    pts = detect_board(gray, CHECKER_9x6_1MM)
    assert pts.shape == (54, 2)
    pts2, ids = detect_board(gray, CHECKER_9x6_1MM, return_ids=True)
    np.testing.assert_array_equal(ids, np.arange(54))
    assert detect_board(np.full((200, 200), 128, np.uint8), CHECKER_9x6_1MM) is None
    # wrong size: no board
    assert detect_board(gray, {**CHECKER_9x6_1MM, "cols": 10}) is None


# -- real stereo ----------------------------------------------------------------------------
def test_opencv_stereo_figures(stereo_result):
    res = stereo_result
    left, right = res.group["left"], res.group["right"]
    assert res.group.names == ["left", "right"]
    np.testing.assert_allclose(left.R, np.eye(3))
    np.testing.assert_allclose(left.t, 0)
    assert res.extra["stereo"]["rms_px"] <= 0.5
    pair = res.extra["stereo"]["pairs"]["left-right"]
    assert pair["n_pairs"] == 13 and pair["rms_px"] <= 0.5
    for cam in (left, right):
        assert abs(cam.K[0, 0] - 536) / 536 < 0.02
        assert cam.image_size == (640, 480)
    # baseline about 3.3 square widths (square_mm = 1), mostly along x
    base = right.center - left.center
    assert 3.1 < np.linalg.norm(base) < 3.5
    assert abs(base[0]) > 0.95 * np.linalg.norm(base)
    info = res.extra["cameras"]["left"]
    assert info["n_images"] == 13 and info["rms_px"] < 0.5
    assert list(res.per_image.columns) == ["view", "image", "rms_px", "used", "reason"]
    assert len(res.per_image) == 26 and res.per_image["used"].all()


def test_write_read_roundtrip(stereo_result, tmp_path):
    path = tmp_path / "calibration.yaml"
    write_calibration(stereo_result.group, path, extra=stereo_result.extra)
    back = read_calibration(path)
    np.testing.assert_allclose(back["right"].K, stereo_result.group["right"].K, rtol=1e-9)
    np.testing.assert_allclose(back["right"].t, stereo_result.group["right"].t, atol=1e-8)


def test_qc_figure(stereo_result, tmp_path):
    out = tmp_path / "qc" / "calibration.png"
    qc_figure(stereo_result, out)
    assert out.is_file() and out.stat().st_size > 1000
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mono_and_outlier_drop(tmp_path):
    if not STEREO.is_dir():
        pytest.skip(f"real data not available: {STEREO}")
    root = _make_exp(tmp_path / "exp", ["left"], CHECKER_9x6_1MM)
    files = sorted(STEREO.glob("left*.jpg"))[:9]
    for f in files:
        (root / "calib" / "left" / f.name).symlink_to(f)
    # One image warped by a wavy displacement (amplitude 4 px): the board is still found
    # but fits no pinhole camera, so it must be dropped.
    img = cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE)
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float32)
    warped = cv2.remap(img, xx + 4 * np.sin(yy / 15), yy + 4 * np.cos(xx / 17), cv2.INTER_LINEAR)
    cv2.imwrite(str(root / "calib" / "left" / "left99.png"), warped)
    res = calibrate(load_experiment(root), {"max_images": 10})
    cam = res.group["left"]
    np.testing.assert_allclose(cam.R, np.eye(3))
    np.testing.assert_allclose(cam.t, 0)
    assert "stereo" not in res.extra
    df = res.per_image
    assert len(df) == 10
    info = res.extra["cameras"]["left"]
    assert info["dropped"] == ["left99"]
    assert info["n_images"] == int(df["used"].sum()) == 9
    row = df[df["image"] == "left99"].iloc[0]
    assert not row["used"] and row["reason"].startswith("rms") and row["rms_px"] > 1.0
    assert abs(cam.K[0, 0] - 536) / 536 < 0.02
    # max_images caps the images read per view (evenly spaced)
    res = calibrate(load_experiment(root), {"max_images": 4})
    assert len(res.per_image) == 4


# -- ChArUco ----------------------------------------------------------------------------------
def test_charuco_two_views(tmp_path):
    if not ANIPOSE.is_dir():
        pytest.skip(f"real data not available: {ANIPOSE}")
    root = _make_exp(tmp_path / "exp", ["top", "mid"], ANIPOSE_BOARD)
    for v in ("top", "mid"):
        shutil.rmtree(root / "calib" / v)
        (root / "calib" / v).symlink_to(ANIPOSE / v)
    gray = cv2.imread(str(sorted((ANIPOSE / "top").glob("*.jpg"))[0]), cv2.IMREAD_GRAYSCALE)
    pts, ids = detect_board(gray, ANIPOSE_BOARD, return_ids=True)
    assert len(pts) == len(ids) >= 6 and ids.max() < 70
    res = calibrate(load_experiment(root), {"max_images": 10})
    assert res.extra["stereo"]["pairs"]["top-mid"]["n_pairs"] == 10
    assert res.extra["stereo"]["rms_px"] < 0.6
    for v in ("top", "mid"):
        assert res.extra["cameras"][v]["rms_px"] < 0.6
    # top and mid are about 20 cm apart (24 mm squares)
    assert 150 < np.linalg.norm(res.group["mid"].center) < 260


# -- synthetic ground truth -------------------------------------------------------------------
@pytest.fixture(scope="module")
def synth_result(tmp_path_factory):
    synth = pytest.importorskip("zf3d.synth")
    out = tmp_path_factory.mktemp("synth") / "exp"
    synth.make_experiment(out, fish=1, frames=2, n_boards=12)
    res = calibrate(load_experiment(out), {})
    return res, read_calibration(out / "gt" / "cameras.yaml"), out


def _synth_errors(res, gt):
    k_err = max(
        float(np.abs(res.group[v].K - gt[v].K).max() / gt[v].K[0, 0]) for v in ("top", "front")
    )
    est, true = res.group["front"], gt["front"]
    t_err = float(np.linalg.norm(est.t - true.t))
    c_err = float(np.linalg.norm(est.center - true.center))
    r_err = _rot_deg(est.R @ true.R.T)
    return k_err, t_err, c_err, r_err


def test_synthetic_recovers_cameras(synth_result):
    res, gt, _ = synth_result
    assert res.group.names == ["top", "front"]
    assert res.extra["stereo"]["rms_px"] < 0.3
    k_err, t_err, c_err, r_err = _synth_errors(res, gt)
    # Issue 3: K within 1 %, the relative pose within 1 mm and 0.2 deg. Measured with 12
    # shared + 12 single-view boards per camera (seeds 0-3): K 0.02-0.07 %, translation
    # 0.17-0.55 mm, camera centre 0.26-0.65 mm, rotation 0.02-0.07 deg. (Boards rendered
    # 2 x 2 supersampled gave up to 2.2 mm: aliased edges bias the corners.)
    assert k_err < 0.01
    assert t_err < 1.0 and c_err < 1.0
    assert r_err < 0.2


# -- bad input --------------------------------------------------------------------------------
def test_no_board_found(tmp_path):
    root = _make_exp(tmp_path / "exp", ["top"], CHECKER_9x6_1MM)
    rng = np.random.default_rng(0)
    for i in range(4):
        img = rng.integers(0, 255, (120, 160), dtype=np.uint8)
        cv2.imwrite(str(root / "calib" / "top" / f"{i:02d}.png"), img)
    with pytest.raises(Zf3dError, match=r"no 9x6 checkerboard board found in any of the 4 images"):
        calibrate(load_experiment(root), {})


def test_mixed_image_sizes(tmp_path):
    root = _make_exp(tmp_path / "exp", ["top"], CHECKER_9x6_1MM)
    cv2.imwrite(str(root / "calib" / "top" / "01.png"), np.zeros((120, 160), np.uint8))
    cv2.imwrite(str(root / "calib" / "top" / "02.png"), np.zeros((100, 160), np.uint8))
    with pytest.raises(Zf3dError, match=r"02\.png: image size 160x100"):
        calibrate(load_experiment(root), {})


def test_missing_calib_folder(tmp_path):
    root = _make_exp(tmp_path / "exp", ["top"], CHECKER_9x6_1MM)
    shutil.rmtree(root / "calib" / "top")
    with pytest.raises(Zf3dError, match="no board images for view 'top'"):
        calibrate(load_experiment(root), {})


def test_views_without_shared_images(tmp_path):
    if not STEREO.is_dir():
        pytest.skip(f"real data not available: {STEREO}")
    root = _make_exp(tmp_path / "exp", ["left", "right"], CHECKER_9x6_1MM)
    for f in sorted(STEREO.glob("left*.jpg"))[:5]:
        (root / "calib" / "left" / f"a{f.stem[4:]}.jpg").symlink_to(f)
    for f in sorted(STEREO.glob("right*.jpg"))[:5]:
        (root / "calib" / "right" / f"b{f.stem[5:]}.jpg").symlink_to(f)
    with pytest.raises(Zf3dError, match="view 'right' shares no usable board image"):
        calibrate(load_experiment(root), {})


def _copy_calib(src: Path, root: Path, views, select=lambda view, f: True) -> None:
    for v in views:
        for f in sorted((src / "calib" / v).glob("*.png")):
            if select(v, f):
                (root / "calib" / v / f.name).symlink_to(f)


def test_rational_model_on_request(synth_result):
    _, gt, src = synth_result
    res = calibrate(load_experiment(src), {"distortion": "rational"})
    for v in ("top", "front"):
        assert len(res.group[v].dist) == 8  # k1 k2 p1 p2 k3 k4 k5 k6
        assert res.extra["cameras"][v]["rms_px"] < 0.1
        # the extra terms trade off against k1..k3: compare the lens, not the coefficients
        px = np.stack(np.meshgrid(np.linspace(20, 620, 7), np.linspace(20, 490, 6)), -1)
        px = px.reshape(-1, 2)
        o, d = res.group[v].rays(px)
        o_t, d_t = gt[v].rays(px)
        ang = np.degrees(np.arccos(np.clip(np.sum(d * d_t, axis=1), -1, 1)))
        assert ang.max() < 0.1  # deg, over the whole image
    with pytest.raises(Zf3dError, match="calibrate.distortion = 'fisheye'"):
        calibrate(load_experiment(src), {"distortion": "fisheye"})


def test_alternation_check_rejects_a_grid_laid_across_the_squares(synth_result):
    from zf3d.calibrate import _alternates

    _, _, src = synth_result
    gray = cv2.imread(str(src / "calib" / "top" / "board_00.png"), cv2.IMREAD_GRAYSCALE)
    ok, c = cv2.findChessboardCornersSB(gray, (9, 6), flags=cv2.CALIB_CB_EXHAUSTIVE)
    assert ok
    pts = c.reshape(6, 9, 2).astype(float)
    assert _alternates(gray, pts)
    # the same grid moved by half a square: cells centred on the corners, no alternation
    half = 0.5 * (pts[1:, 1:] - pts[:-1, :-1]).mean(axis=(0, 1))
    assert not _alternates(gray, pts + half)
    # one column dropped and the board's outer edge taken for it (what
    # findChessboardCornersSB returns for a 10 x 6 request on some oblique views)
    edge = 2 * pts[:, -1:] - pts[:, -2:-1]
    assert not _alternates(gray, np.concatenate([pts[:, 1:], edge], axis=1))


def test_board_spec_mismatch(synth_result, tmp_path):
    _, _, src = synth_result
    # The synthetic board has 9 x 6 inner corners; 10 x 6 or 9 x 7 find nothing. (6 x 9,
    # swapped, is found: it is the same grid turned by 90 deg, a valid calibration.)
    for cols, rows in [(10, 6), (9, 7)]:
        board = {"type": "checkerboard", "cols": cols, "rows": rows, "square_mm": 20}
        root = _make_exp(tmp_path / f"exp{cols}", ["top"], board)
        _copy_calib(src, root, ["top"], lambda v, f: f.stem < "board_04")
        with pytest.raises(
            Zf3dError, match=rf"no {cols}x{rows} checkerboard board found in any of the 4 images"
        ) as err:
            calibrate(load_experiment(root), {})
        assert "\n" not in str(err.value) and "cols/rows" in str(err.value)


def test_camera_sharing_no_board_view(synth_result, tmp_path):
    _, _, src = synth_result
    board = {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20}
    root = _make_exp(tmp_path / "exp", ["top", "front"], board)
    # front keeps only its single-view boards: no instant in common with top.
    _copy_calib(src, root, ["top", "front"], lambda v, f: v == "top" or "solo" in f.stem)
    with pytest.raises(Zf3dError, match="view 'front' shares no usable board image"):
        calibrate(load_experiment(root), {})


def test_calibration_video(synth_result, tmp_path):
    _, gt, src = synth_result
    board = {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20}
    root = _make_exp(tmp_path / "exp", ["top"], board)
    (root / "calib" / "top").rmdir()
    files = sorted((src / "calib" / "top").glob("*.png"))
    path = root / "calib" / "top.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (640, 512), isColor=False)
    assert vw.isOpened()
    for f in files:
        vw.write(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
    vw.release()
    res = calibrate(load_experiment(root), {"max_images": 16})
    df = res.per_image
    assert len(df) == 16 and df["image"].str.startswith("frame").all()
    assert res.extra["cameras"]["top"]["n_images"] >= 12
    cam = res.group["top"]
    assert abs(cam.K[0, 0] - gt["top"].K[0, 0]) / gt["top"].K[0, 0] < 0.01
    assert np.abs(cam.K[:2, 2] - gt["top"].K[:2, 2]).max() < 5


def _cli_calibrate(src: Path, root: Path, world: dict) -> tuple[int, Path]:
    from zf3d.cli import main

    shutil.copytree(src, root, ignore=shutil.ignore_patterns("gt"))
    cfg = yaml.safe_load((root / "experiment.yaml").read_text())
    cfg["world"] = world
    (root / "experiment.yaml").write_text(yaml.safe_dump(cfg))
    out = root / "out"
    return main(["calibrate", str(root), "--out", str(out)]), out


def test_world_frame_tank_references(synth_result, tmp_path):
    from zf3d.synth import load_tank_pose
    from zf3d.world import transform_group

    _, gt, src = synth_result
    R_tank, t_tank = load_tank_pose(src)  # X_top = R_tank X_tank + t_tank
    corners = np.array([[x, y, z] for x in (0, 290) for y in (0, 290) for z in (0, 150)], float)
    refs = {}
    for v in ("top", "front"):
        px = gt[v].project(corners @ R_tank.T + t_tank)
        inside = (px >= 0).all(axis=1) & (px < [640, 512]).all(axis=1)
        assert inside.sum() >= 4
        refs[v] = {"pixels": px[inside].tolist(), "points_mm": corners[inside].tolist()}
    code, out = _cli_calibrate(src, tmp_path / "exp", {"references": refs})
    assert code == 0
    cal = read_calibration(out / "calibration.yaml")
    assert cal.world == "tank"
    info = cal.metadata["world"]
    assert max(info["mean_residual_px"].values()) < 1.0
    true = transform_group(gt, R_tank.T, -R_tank.T @ t_tank, "tank")
    for v in ("top", "front"):
        assert np.linalg.norm(cal[v].center - true[v].center) < 2.0
        assert _rot_deg(cal[v].R @ true[v].R.T) < 0.2


def test_world_frame_board_image(synth_result, tmp_path):
    _, _, src = synth_result
    code, out = _cli_calibrate(src, tmp_path / "exp", {"board_image": "board_03"})
    assert code == 0
    cal = read_calibration(out / "calibration.yaml")
    assert cal.world == "board:board_03"
    assert cal.metadata["world"]["mean_residual_px"]["top"] < 0.5
    # The board's first detected corner is the origin; the board lies in z = 0.
    img = cv2.imread(str(src / "calib" / "top" / "board_03.png"), cv2.IMREAD_GRAYSCALE)
    pts = detect_board(img, {"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20})
    obj = board_object_points({"type": "checkerboard", "cols": 9, "rows": 6, "square_mm": 20})
    assert np.abs(cal["top"].project(obj) - pts).max() < 0.5
    np.testing.assert_allclose(cal["top"].project(np.zeros(3))[0], pts[0], atol=0.5)


def test_world_board_image_missing(synth_result, tmp_path):
    _, _, src = synth_result
    code, out = _cli_calibrate(src, tmp_path / "exp", {"board_image": "nope"})
    assert code == 2
    assert not (out / "calibration.yaml").exists()

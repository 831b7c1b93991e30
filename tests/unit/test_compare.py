"""zf3d.calibrate.compare: synthetic differences, and the anipose_4cam shipped calibration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from zf3d.calibrate import calibrate, compare
from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.anipose import read_anipose_toml
from zf3d.io.experiment import load_experiment

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
ANIPOSE = DATA / "anipose_4cam"
VIEWS = ["back", "mid", "side", "top"]
K = np.array([[1000.0, 0, 640], [0, 1000.0, 512], [0, 0, 1]])


def _rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_compare_synthetic_is_frame_independent():
    a = CameraGroup(
        [Camera("a", K, np.zeros(5)), Camera("b", K, np.zeros(5), _rz(10), [100.0, 0, 0])]
    )
    # The same rig in another world frame, with b's focal length +2 % and rotated 1 deg more.
    W, w = _rz(33) @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), np.array([5.0, -7, 300])
    cams = []
    for c in a.cameras:
        R, t = c.R @ W.T, c.t - c.R @ W.T @ w  # x_cam = R (W^T (Y - w)) + t
        cams.append(Camera(c.name, c.K.copy(), c.dist, R, t))
    cams[1].K[0, 0] *= 1.02
    cams[1].dist = np.array([0.1, 0, 0, 0])
    C = cams[1].center
    cams[1].R = _rz(1.0) @ cams[1].R
    cams[1].t = -cams[1].R @ C
    df = compare(a, CameraGroup(cams + [Camera("c", K)]))
    assert list(df["camera"]) == ["a", "b"]
    row = df.set_index("camera").loc["b"]
    assert np.isclose(row["dfx_px"], 20.0) and np.isclose(row["dfx_pct"], 2.0)
    assert np.isclose(row["ddist_max"], 0.1)
    assert np.isclose(row["rot_deg"], 1.0, atol=1e-9)
    assert row["center_mm"] < 1e-9
    assert np.allclose(df.set_index("camera").loc["a", ["rot_deg", "center_mm"]], 0.0)
    with pytest.raises(Zf3dError, match="share no camera"):
        compare(a, CameraGroup([Camera("x", K)]))


@pytest.fixture(scope="module")
def anipose_calibration(tmp_path_factory):
    if not ANIPOSE.is_dir():
        pytest.skip(f"real data not available: {ANIPOSE} (see ../shared/data/README.md)")
    root = tmp_path_factory.mktemp("anipose") / "exp"
    (root / "detections").mkdir(parents=True)
    (root / "calib").mkdir()
    for v in VIEWS:
        (root / "detections" / f"{v}.csv").write_text("frame,x,y\n")
        (root / "calib" / v).symlink_to(ANIPOSE / v)
    cfg = {"fish": 1, "views": VIEWS, "board": {"name": "anipose_charuco"}}
    (root / "experiment.yaml").write_text(yaml.safe_dump(cfg))
    return calibrate(load_experiment(root), {})


def test_anipose_all_cameras_calibrated(anipose_calibration):
    for v in VIEWS:
        assert anipose_calibration.extra["cameras"][v]["rms_px"] <= 1.0


def test_compare_flags_the_wrong_shipped_camera(anipose_calibration):
    shipped = read_anipose_toml(ANIPOSE / "calibration.toml")
    df = compare(anipose_calibration.group, shipped).set_index("camera")
    assert list(df.index) == VIEWS
    good = df.drop(index="side")
    # "side" duplicates "top" in the shipped file: far off in pose and focal length ...
    assert df.loc["side", "rot_deg"] > 20 and df.loc["side", "center_mm"] > 100
    assert df.loc["side", "rot_deg"] > 10 * good["rot_deg"].max()
    assert df.loc["side", "center_mm"] > 10 * good["center_mm"].max()
    assert df["center_mm"].idxmax() == "side" and df["rot_deg"].idxmax() == "side"
    # ... while the other cameras agree to a few degrees and a few cm.
    assert good["rot_deg"].max() < 3 and good["center_mm"].max() < 20
    assert good["dfx_pct"].abs().max() < 5

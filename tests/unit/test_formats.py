"""Calibration formats: aniposelib calibration.toml, 3D-ZeF calibrations."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from zf3d.camera import Camera, CameraGroup, triangulate_rays
from zf3d.errors import Zf3dError
from zf3d.io.anipose import read_anipose_toml, write_anipose_toml
from zf3d.io.zef import read_json_with_comments, read_zef_calibration

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _data(*parts: str) -> Path:
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} (see ../shared/data/README.md)")
    return p


# -- anipose ----------------------------------------------------------------------------------
def test_anipose_round_trip(tmp_path, stereo_group):
    stereo_group.metadata = {"note": 'a "quoted" value', "n": 3}
    path = tmp_path / "calibration.toml"
    write_anipose_toml(stereo_group, path)
    back = read_anipose_toml(path)
    assert back.names == stereo_group.names
    assert back.metadata == {"note": 'a "quoted" value', "n": 3}
    for a, b in zip(stereo_group.cameras, back.cameras, strict=True):
        np.testing.assert_allclose(b.K, a.K, atol=1e-12)
        np.testing.assert_allclose(b.dist, a.dist, atol=1e-15)
        np.testing.assert_allclose(b.R, a.R, atol=1e-12)
        np.testing.assert_allclose(b.t, a.t, atol=1e-9)
        assert b.image_size == a.image_size
    X = np.random.default_rng(0).uniform([-100, -100, 450], [100, 100, 650], (50, 3))
    np.testing.assert_allclose(back.project(X), stereo_group.project(X), atol=1e-8)


def test_anipose_shipped_file():
    group = read_anipose_toml(_data("anipose_4cam", "calibration.toml"))
    assert group.names == ["back", "mid", "side", "top"]
    for cam in group.cameras:
        assert cam.image_size == (1280, 1024)
        assert 500 < cam.K[0, 0] < 1500 and np.isclose(cam.K[0, 0], cam.K[1, 1])
        assert abs(cam.K[0, 2] - 639.5) < 1 and abs(cam.K[1, 2] - 511.5) < 1
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    # The known defect of the shipped file: "side" duplicates "top".
    np.testing.assert_array_equal(group["side"].t, group["top"].t)


def test_anipose_bad_input(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[metadata]\n")
    with pytest.raises(Zf3dError, match="no \\[cam_0\\]"):
        read_anipose_toml(p)
    p.write_text("[cam_0\n")
    with pytest.raises(Zf3dError, match="not valid TOML"):
        read_anipose_toml(p)
    p.write_text('[cam_0]\nname = "a"\nmatrix = [1, 2]\nrotation = [0, 0, 0]\n')
    with pytest.raises(Zf3dError, match="needs matrix"):
        read_anipose_toml(p)


# -- 3D-ZeF -----------------------------------------------------------------------------------
def test_json_with_comments(tmp_path):
    p = tmp_path / "x.json"
    p.write_text('/* head */ {"K": [ /* rows */ 1, 2], /* multi\nline */ "a": "b"}')
    assert read_json_with_comments(p) == {"K": [1, 2], "a": "b"}
    p.write_text("/* unterminated {")
    with pytest.raises(Zf3dError, match="not valid JSON"):
        read_json_with_comments(p)


def _gt(seq: Path):
    gt = pd.read_csv(seq / "gt.txt")
    X = gt[["3d_x", "3d_y", "3d_z"]].to_numpy(float) * 10.0  # cm -> mm
    px = np.stack(
        [gt[["camT_x", "camT_y"]].to_numpy(float), gt[["camF_x", "camF_y"]].to_numpy(float)]
    )
    return X, px


def _median_error(group: CameraGroup, X: np.ndarray, px: np.ndarray) -> float:
    o, d = group.rays(px)
    pts, _ = triangulate_rays(o, d)
    return float(np.nanmedian(np.linalg.norm(pts - X, axis=1)))


def test_zef_import_poses_and_interfaces():
    group = read_zef_calibration(_data("3dzef", "01"))
    assert group.names == ["top", "front"] and group.world == "tank"
    res = {k: np.mean(v) for k, v in group.metadata["pnp_residuals_px"].items()}
    assert 5.0 <= res["top"] <= 8.0, res
    assert 9.0 <= res["front"] <= 13.0, res
    top, front = group["top"], group["front"]
    assert top.center[2] < -100  # above the water (z is depth)
    assert front.center[1] > 290  # in front of the front glass
    np.testing.assert_allclose(top.interface.normal, [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(front.interface.normal, [0, 1, 0], atol=1e-12)
    assert top.K.shape == (3, 3) and len(top.dist) == 14


@pytest.mark.parametrize("seq", ["01", "02"])
def test_zef_triangulation_reproduces_ground_truth(seq):
    path = _data("3dzef", seq)
    X, px = _gt(path)
    group = read_zef_calibration(path)  # n = 1.33, the benchmark's value
    refr = _median_error(group, X, px)
    pinhole = _median_error(group.pinhole(), X, px)
    assert refr <= 0.01, refr  # the ground truth is given to 0.001 cm
    assert 5.0 <= pinhole <= 10.0, pinhole
    # With n = 1.333 the agreement is still within the 0.01 cm.
    assert _median_error(read_zef_calibration(path, n_water=1.333), X, px) <= 0.1
    # Projecting the ground truth lands near the annotated pixels (a few px: the two
    # annotated rays are skew by a few mm, and the ground truth is their midpoint).
    reproj = np.linalg.norm(group.project(X) - px, axis=-1)
    assert np.nanmedian(reproj) < 10.0


def test_zef_missing_files(tmp_path):
    with pytest.raises(Zf3dError, match="not found"):
        read_zef_calibration(tmp_path / "nope")
    with pytest.raises(Zf3dError, match="cam1_intrinsic.json: file not found"):
        read_zef_calibration(tmp_path)


def test_group_pinhole_drops_interfaces():
    cam = Camera("a", np.eye(3), interface={"point": [0, 0, 5], "normal": [0, 0, 1]})
    assert cam.interface is not None and CameraGroup([cam]).pinhole()[0].interface is None


def test_atomic_writes_get_the_usual_file_permissions(tmp_path):
    import os

    import pandas as pd

    from zf3d.io.tables import write_table

    umask = os.umask(0o022)
    try:
        write_table(pd.DataFrame({"a": [1]}), tmp_path / "t.csv")
    finally:
        os.umask(umask)
    assert (tmp_path / "t.csv").stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600

"""Tests of zf3d.world: world frames from reference points or a board image."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.experiment import load_experiment
from zf3d.world import apply_world, references_from_spec, transform_group, world_transform

TANK = np.array([[x, y, z] for x in (0, 290) for y in (0, 290) for z in (0, 150)], float)


def _rot(axis: str, deg: float) -> np.ndarray:
    import cv2

    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return cv2.Rodrigues(v)[0]


def _rig() -> tuple[CameraGroup, np.ndarray, np.ndarray]:
    """Two cameras in the top camera's frame and a tank -> top-frame transform."""
    K = [[900, 0, 320], [0, 900, 256], [0, 0, 1]]
    top = Camera("top", K, [-0.1, 0.05, 0, 0, 0], image_size=(640, 512))
    R_f = _rot("x", -85) @ _rot("y", 3)
    front = Camera("front", K, [-0.1, 0.04, 0, 0, 0], R_f, [10, -600, 650], (640, 512))
    R_tank = _rot("z", 2) @ _rot("x", 1)
    t_tank = np.array([-150.0, -150.0, 580.0])
    return CameraGroup([top, front]), R_tank, t_tank


def _refs(group, R_tank, t_tank, views):
    out = {}
    for v in views:
        px = group[v].project(TANK @ R_tank.T + t_tank)
        out[v] = {"pixels": px.tolist(), "points_mm": TANK.tolist()}
    return out


def test_transform_group_moves_points_consistently():
    group, R, t = _rig()
    X_old = np.array([[10.0, 20, 600], [-50, 30, 550]])
    new = transform_group(group, R, t, "new")
    for c_old, c_new in zip(group.cameras, new.cameras, strict=True):
        np.testing.assert_allclose(c_new.project(X_old @ R.T + t), c_old.project(X_old))
    assert new.world == "new"


@pytest.mark.parametrize("views", [["top"], ["front"], ["top", "front"]])
def test_references_recover_the_tank_frame(views):
    group, R_tank, t_tank = _rig()
    spec = {"references": _refs(group, R_tank, t_tank, views)}
    R, t, res = world_transform(group, references_from_spec(spec))
    # X_tank = R_tank^T (X_top - t_tank)
    np.testing.assert_allclose(R, R_tank.T, atol=1e-9)
    np.testing.assert_allclose(t, -R_tank.T @ t_tank, atol=1e-6)
    assert set(res) == set(views) and max(r.max() for r in res.values()) < 1e-6


def test_references_least_squares_over_cameras():
    group, R_tank, t_tank = _rig()
    spec = {"references": _refs(group, R_tank, t_tank, ["top", "front"])}
    rng = np.random.default_rng(1)
    for r in spec["references"].values():
        r["pixels"] = (np.asarray(r["pixels"]) + rng.normal(0, 1.0, (len(TANK), 2))).tolist()
    new, info = apply_world(group, spec, None, None, "experiment.yaml")
    assert new.world == "tank" and info["frame"] == "tank"
    true = transform_group(group, R_tank.T, -R_tank.T @ t_tank, "tank")
    for v in ("top", "front"):
        assert np.linalg.norm(new[v].center - true[v].center) < 3.0
        assert 0.3 < info["mean_residual_px"][v] < 2.5
        assert len(info["residuals_px"][v]) == len(TANK)


def test_bad_references():
    group, R_tank, t_tank = _rig()
    refs = _refs(group, R_tank, t_tank, ["top"])
    with pytest.raises(Zf3dError, match="at least 4"):
        r = {"pixels": refs["top"]["pixels"][:3], "points_mm": refs["top"]["points_mm"][:3]}
        references_from_spec({"references": {"top": r}})
    with pytest.raises(Zf3dError, match="5 pixels but 8 points_mm"):
        r = {"pixels": refs["top"]["pixels"][:5], "points_mm": refs["top"]["points_mm"]}
        references_from_spec({"references": {"top": r}})
    with pytest.raises(Zf3dError, match="view 'side' is not a calibrated camera"):
        world_transform(group, references_from_spec({"references": {"side": refs["top"]}}))
    assert apply_world(group, None, None, None, "x") == (group, {})


def test_schema_accepts_and_rejects_world(tmp_path):
    (tmp_path / "detections").mkdir()
    (tmp_path / "detections" / "top.csv").write_text("frame,x,y\n")
    px = [[0, 0], [1, 0], [1, 1], [0, 1]]
    pts = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    good = [
        {"references": {"top": {"pixels": px, "points_mm": pts}}},
        {"board_image": "board_00"},
    ]
    for world in good:
        cfg = {"fish": 1, "views": ["top"], "world": world}
        (tmp_path / "experiment.yaml").write_text(yaml.safe_dump(cfg))
        assert load_experiment(tmp_path).config["world"] == world
    bad = [
        {"references": {"top": {"pixels": px[:3], "points_mm": pts[:3]}}},
        {"board_image": "a", "references": {"top": {"pixels": px, "points_mm": pts}}},
        {"origin": [0, 0, 0]},
    ]
    for world in bad:
        cfg = {"fish": 1, "views": ["top"], "world": world}
        (tmp_path / "experiment.yaml").write_text(yaml.safe_dump(cfg))
        with pytest.raises(Zf3dError):
            load_experiment(tmp_path)

"""Shared fixtures and paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def shared_data(*parts: str) -> Path:
    """Path under ../shared/data, skipping the test with a reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"{p} is absent (real data lives in ../shared/data next to the checkout)")
    return p


def look_at(eye, target, up=(0.0, 0.0, -1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) for a camera at ``eye`` looking at ``target`` (mm)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


@pytest.fixture
def stereo_group():
    """Two distorted cameras, a top and a front one, around a 290 mm tank."""
    from zf3d.camera import Camera, CameraGroup

    K = np.array([[900.0, 0, 322], [0, 900.0, 254], [0, 0, 1]])
    top = Camera("top", K, [-0.12, 0.05, 0.001, -0.001, 0.0], np.eye(3), np.zeros(3), (640, 512))
    R, t = look_at([0, 500, 550], [0, 0, 550], up=(0, 0, -1))
    front = Camera("front", K * [[1.01], [1.01], [1]], [-0.1, 0.04, 0, 0, 0], R, t, (640, 512))
    return CameraGroup([top, front])

"""Tests of zf3d.view3d: the Open3D line set, its .ply, offscreen renders."""

import numpy as np
import pandas as pd
import pytest

from zf3d.errors import Zf3dError
from zf3d.view3d import render_views, trajectory_lineset, write_ply


def _tracks():
    rows = []
    for f in range(20):
        rows.append((f, 0, f * 1.0, 0.0, 500.0))
        # fish 1: missing frame 10 (a gap), NaN position at frame 15
        if f != 10:
            rows.append((f, 1, 0.0, f * 2.0, np.nan if f == 15 else 510.0))
    return pd.DataFrame(rows, columns=["frame", "id", "x", "y", "z"])


def test_lineset_joins_consecutive_frames_of_each_fish():
    t = _tracks()
    ls = trajectory_lineset(t, box=False)
    lines = np.asarray(ls.lines)
    # fish 0: 19 segments; fish 1: frames 0-9, 11-14, 16-19 -> 9 + 3 + 3
    assert len(lines) == 19 + 9 + 3 + 3
    pts = np.asarray(ls.points)
    step = np.linalg.norm(pts[lines[:, 1]] - pts[lines[:, 0]], axis=1)
    assert np.allclose(step[:19], 1.0) and np.allclose(step[19:], 2.0)
    cols = np.asarray(ls.colors)
    assert len(cols) == len(lines) and len({tuple(c) for c in cols}) == 2  # a colour per fish
    boxed = trajectory_lineset(t)
    assert len(boxed.lines) == len(lines) + 12  # the bounding box's edges


def test_ply_round_trip(tmp_path):
    import open3d as o3d

    path = write_ply(_tracks(), tmp_path / "tracks3d.ply")
    back = o3d.io.read_line_set(str(path))
    assert len(back.lines) == 19 + 15 + 12
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left


def test_no_finite_position_is_an_error():
    t = _tracks().assign(z=np.nan)
    with pytest.raises(Zf3dError, match="no finite"):
        trajectory_lineset(t)


def test_offscreen_views_show_the_tracks():
    try:
        images = render_views(_tracks(), size=(160, 120))
    except Zf3dError as exc:  # no Vulkan / EGL driver on this machine
        pytest.skip(str(exc))
    assert list(images) == ["oblique", "top", "side"]
    for img in images.values():
        assert img.shape == (120, 160, 3) and img.dtype == np.uint8
        lum = img.min(axis=-1)
        assert (lum > 250).mean() > 0.9  # a white background
        assert (lum < 200).sum() >= 20  # with the lines drawn on it

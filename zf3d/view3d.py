"""3D views of trajectories with Open3D: a coloured LineSet (``.ply``) and offscreen renders.

The LineSet joins each fish's consecutive 3D positions (mm) with segments in the fish's
colour, plus the grey wireframe box that bounds all positions; MeshLab, CloudCompare or
``open3d.visualization.draw_geometries`` open the ``.ply``. :func:`render_views` draws it
offscreen (Open3D's Filament renderer; on a machine without a GPU, Mesa's llvmpipe
Vulkan driver) from a few viewpoints for the report.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

VIEWPOINTS = ("oblique", "top", "side")


def _view_directions(up: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Viewpoint name to (direction from the scene centre to the eye, camera up)."""
    up = up / np.linalg.norm(up)
    h1 = np.array([1.0, 0.0, 0.0]) - up[0] * up  # world x, made horizontal
    if np.linalg.norm(h1) < 1e-6:
        h1 = np.array([0.0, 1.0, 0.0]) - up[1] * up
    h1 /= np.linalg.norm(h1)
    h2 = np.cross(up, h1)
    oblique = up + h1 - h2
    return {
        "oblique": (oblique / np.linalg.norm(oblique), up),
        "top": (up, h2),
        "side": (-h2, up),
    }


def _colours(ids: np.ndarray) -> np.ndarray:
    """RGB in [0, 1] per fish id, the matplotlib tab10 / tab20 colours of the figures."""
    import matplotlib

    uniq = np.unique(ids)
    cmap = matplotlib.colormaps["tab10" if uniq.size <= 10 else "tab20"]
    rank = np.searchsorted(uniq, ids)
    return np.asarray([cmap(int(r) % cmap.N)[:3] for r in rank], dtype=np.float64)


def trajectory_lineset(tracks: pd.DataFrame, box: bool = True):
    """Trajectories as an Open3D LineSet.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id, x, y, z`` (mm); rows with NaN positions break the line.
    box : bool
        Add the grey bounding box of all positions.

    Returns
    -------
    open3d.geometry.LineSet
        Points (n, 3) in mm; one segment per pair of consecutive frames of a fish.

    Raises
    ------
    Zf3dError
        No finite 3D position.
    """
    import open3d as o3d

    t = tracks.sort_values(["id", "frame"])
    p = t[["x", "y", "z"]].to_numpy(np.float64)
    ok = np.isfinite(p).all(axis=1)
    if not ok.any():
        raise Zf3dError("view3d: the tracks have no finite x, y, z position")
    ids, frames = t["id"].to_numpy(), t["frame"].to_numpy()
    join = (ids[1:] == ids[:-1]) & (frames[1:] == frames[:-1] + 1) & ok[1:] & ok[:-1]
    start = np.flatnonzero(join)
    lines = np.stack([start, start + 1], axis=1)
    colours = _colours(ids[start]) if start.size else np.zeros((0, 3))
    pts = np.where(ok[:, None], p, 0.0)  # unused points (NaN rows) kept for the indices
    if box:
        lo, hi = p[ok].min(axis=0), p[ok].max(axis=0)
        corners = np.array([[(hi if (k >> i) & 1 else lo)[i] for i in range(3)] for k in range(8)])
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        lines = np.vstack([lines, np.asarray(edges) + len(pts)])
        colours = np.vstack([colours, np.full((len(edges), 3), 0.6)])
        pts = np.vstack([pts, corners])
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(pts), o3d.utility.Vector2iVector(lines))
    ls.colors = o3d.utility.Vector3dVector(colours)
    return ls


def write_ply(tracks: pd.DataFrame, path: str | Path) -> Path:
    """Write :func:`trajectory_lineset` as an ASCII ``.ply``, atomically.

    Returns
    -------
    Path
        The written file.
    """
    import open3d as o3d

    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.ply")  # Open3D picks the format by extension
    try:
        if not o3d.io.write_line_set(str(tmp), trajectory_lineset(tracks), write_ascii=True):
            raise Zf3dError(f"{path}: Open3D could not write the line set")
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def render_views(
    tracks: pd.DataFrame,
    up: tuple[float, float, float] = (0.0, 0.0, -1.0),
    size: tuple[int, int] = (640, 480),
) -> dict[str, np.ndarray]:
    """Offscreen renders of the trajectories from :data:`VIEWPOINTS`.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id, x, y, z`` (mm).
    up : tuple of float
        The world's up direction (towards the water surface). The default suits a world
        frame that is the top camera's (z along its optical axis, i.e. down).
    size : tuple of int
        ``(width, height)`` of each image, px.

    Returns
    -------
    dict of str to ndarray, shape (height, width, 3), uint8
        ``oblique``, ``top`` (looking down along ``-up``) and ``side`` (horizontal) RGB
        images.

    Raises
    ------
    Zf3dError
        Offscreen rendering is unavailable here (no EGL / Vulkan driver).
    """
    import open3d as o3d

    ls = trajectory_lineset(tracks)
    pts = np.asarray(ls.points)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, radius = 0.5 * (lo + hi), max(float(np.linalg.norm(hi - lo)) / 2, 1.0)
    try:
        r = o3d.visualization.rendering.OffscreenRenderer(int(size[0]), int(size[1]))
    except Exception as exc:  # Open3D raises RuntimeError or worse without a driver
        raise Zf3dError(
            f"view3d: Open3D offscreen rendering is unavailable ({exc}); install the Mesa "
            "Vulkan / EGL drivers (apt-get install libvulkan1 mesa-vulkan-drivers)"
        ) from exc
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader = "unlitLine"
    mat.line_width = 2.0
    r.scene.set_background([1.0, 1.0, 1.0, 1.0])
    r.scene.view.set_post_processing(False)  # no tone mapping: the figures' colours
    r.scene.add_geometry("tracks", ls, mat)
    out = {}
    for name, (d, cam_up) in _view_directions(np.asarray(up, dtype=np.float64)).items():
        r.setup_camera(40.0, centre, centre + d * radius * 3.2, cam_up)
        out[name] = np.asarray(r.render_to_image()).copy()
    return out

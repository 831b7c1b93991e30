"""Analysis-ready exports of the final tracks: Parquet tables with units, per-frame kinematics,
the per-fish summary, a ``movement`` netCDF dataset, and the trajectory figure.

Pure pandas/numpy cores (:func:`track_table`, :func:`kinematics`, :func:`summarize`) and one
writer (:func:`write_exports`) that puts, next to the CSV an earlier stage wrote
(``OUT/tracks3d.csv`` or ``OUT/tracks2d/<view>.csv``)::

    <stem>.parquet             per frame and id: position, velocity, quality, observed
    <stem>.kinematics.parquet  per frame and id: speed, acceleration, turning rate, depth
    <stem>.kinematics.csv      the same as CSV
    <stem>.nc                  movement poses dataset (netCDF-4)

Derivatives are taken per fish over runs of consecutive frames: central differences inside a
run, one-sided at its ends, NaN for a frame with no neighbour (numpy.gradient per run).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.io.tables import COV_COLUMNS, atomic_path, write_table

log = logging.getLogger(__name__)

#: Units of the columns zf3d writes; ``{u}`` is the position unit (mm or px).
_UNITS = {
    "time_s": "s",
    "x": "{u}",
    "y": "{u}",
    "z": "{u}",
    "vx": "{u}/s",
    "vy": "{u}/s",
    "vz": "{u}/s",
    "speed": "{u}/s",
    "acceleration": "{u}/s^2",
    "tangential_acceleration": "{u}/s^2",
    "turning_rate": "deg/s",
    "turning_rate_3d": "deg/s",
    "depth": "{u}",
    "sigma_mm": "mm",
    **dict.fromkeys(COV_COLUMNS, "mm^2"),
    "reproj_px": "px",
    "major": "px",
    "minor": "px",
    "angle": "deg",
}

#: Meaning of the columns the exports add to the stage's CSV columns.
COLUMNS = {
    "time_s": "frame / fps, s (frame 0 at t = 0)",
    "vx,vy,vz": "velocity; the smoother's for 3D, finite differences per id over consecutive "
    "frames for 2D (see the velocity metadata entry)",
    "observed": "True: measured in this frame; False: interpolated (3D: n_views == 0, bridged "
    "by the motion prior; 2D: coasting, predicted by the filter)",
    "speed": "|v|",
    "acceleration": "|dv/dt|",
    "tangential_acceleration": "d|v|/dt (signed: > 0 speeding up)",
    "turning_rate": "rate of change of the heading atan2(vy, vx) in the x-y plane, signed "
    "(positive from +x towards +y); NaN where the fish does not move",
    "turning_rate_3d": "rate of change of the 3D direction of v (unsigned)",
    "depth": "z (3D only): position along the z axis of the 3D frame",
}


def units_for(columns, unit: str) -> dict[str, str]:
    """Units of ``columns`` (those zf3d knows) for position unit ``unit`` (``mm`` or ``px``)."""
    return {c: _UNITS[c].format(u=unit) for c in columns if c in _UNITS}


def _neighbours(tracks: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Previous / next row of the same id and consecutive frame (itself when none), steps.

    ``tracks`` must be sorted by ``id, frame`` with a default index. ``steps`` is the number
    of frames between the two (0, 1 or 2), the divisor of a central / one-sided difference.
    """
    n = len(tracks)
    i = np.arange(n)
    fid = tracks["id"].to_numpy()
    f = tracks["frame"].to_numpy()
    link = (fid[1:] == fid[:-1]) & (f[1:] - f[:-1] == 1)  # row k+1 follows row k
    has_prev = np.r_[False, link]
    has_next = np.r_[link, False]
    prev = np.where(has_prev, i - 1, i)
    nxt = np.where(has_next, i + 1, i)
    return prev, nxt, has_prev.astype(int) + has_next.astype(int)


def _derivative(values: np.ndarray, prev, nxt, steps, fps: float) -> np.ndarray:
    """Per-run derivative of ``values`` (rows x k) in units per second."""
    with np.errstate(invalid="ignore", divide="ignore"):
        d = (values[nxt] - values[prev]) * fps / (steps if values.ndim == 1 else steps[:, None])
    d[steps == 0] = np.nan
    return d


def _prepare(tracks: pd.DataFrame, dims: list[str]) -> pd.DataFrame:
    """Rows with a position, sorted by id and frame, default index."""
    return tracks.dropna(subset=list(dims)).sort_values(["id", "frame"]).reset_index(drop=True)


def velocity(tracks: pd.DataFrame, fps: float, dims: list[str]) -> tuple[pd.DataFrame, str]:
    """Velocity per row of ``_prepare(tracks, dims)``.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id``, positions ``dims`` and optionally ``v<dim>`` columns.
    fps : float
        Frame rate, 1/s.
    dims : list of str
        Position columns.

    Returns
    -------
    velocity : DataFrame
        ``v<dim>`` columns (position unit per s), index of the prepared table.
    source : str
        ``"columns"`` when all ``v<dim>`` were given (and complete), else
        ``"finite differences"``.
    """
    t = _prepare(tracks, dims)
    vcols = [f"v{d}" for d in dims]
    if all(c in t.columns for c in vcols) and not t[vcols].isna().any().any():
        return t[vcols].astype(float), "columns"
    prev, nxt, steps = _neighbours(t)
    v = _derivative(t[list(dims)].to_numpy(float), prev, nxt, steps, fps)
    return pd.DataFrame(v, columns=vcols), "finite differences"


def observed_flag(tracks: pd.DataFrame) -> np.ndarray:
    """Whether each row is a measurement (True) or interpolated / predicted (False).

    3D tracks: ``n_views > 0``; 2D tracks: ``not coasting``; otherwise all True.
    """
    if "n_views" in tracks.columns:
        return tracks["n_views"].fillna(0).to_numpy() > 0
    if "coasting" in tracks.columns:
        c = tracks["coasting"]
        if c.dtype != bool:
            c = c.astype(str).str.strip().str.lower().isin(["true", "1", "yes"])
        return ~c.to_numpy(bool)
    return np.ones(len(tracks), bool)


def track_table(tracks: pd.DataFrame, fps: float, dims: list[str]) -> tuple[pd.DataFrame, str]:
    """The per-frame export table: the stage's columns plus time, velocity and ``observed``.

    Parameters
    ----------
    tracks : DataFrame
        A stage's tracks (``frame, id``, positions ``dims``, quality columns...).
    fps : float
        Frame rate, 1/s.
    dims : list of str
        Position columns, ``["x", "y", "z"]`` (mm) or ``["x", "y"]`` (px).

    Returns
    -------
    table : DataFrame
        Rows with a position sorted by ``id, frame``; columns ``frame, time_s, id``, the
        positions, ``v<dim>``, the other input columns in their order, ``observed`` (bool).
    velocity_source : str
        See :func:`velocity`.
    """
    t = _prepare(tracks, dims)
    v, source = velocity(t, fps, dims)
    head = ["frame", "time_s", "id", *dims, *v.columns]
    out = t.drop(columns=[c for c in v.columns if c in t.columns]).assign(
        time_s=t["frame"].to_numpy(float) / fps, **{c: v[c].to_numpy() for c in v.columns}
    )
    out["observed"] = observed_flag(t)
    rest = [c for c in out.columns if c not in head and c != "observed"]
    return out[[*head, *rest, "observed"]], source


def _angle(a: np.ndarray, b: np.ndarray, signed: bool) -> np.ndarray:
    """Angle from vectors ``a`` to ``b`` (rows), rad; signed in the plane of the first two
    components (positive from +x towards +y) or unsigned in 3D."""
    dot = np.einsum("ij,ij->i", a, b)
    if signed:
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        return np.arctan2(cross, dot)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), dot)


def kinematics(
    tracks: pd.DataFrame, fps: float, dims: list[str], min_speed: float = 0.0
) -> pd.DataFrame:
    """Per-frame kinematics of each fish.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id``, positions ``dims`` (mm for 3D, px for 2D) and optionally velocity
        columns ``v<dim>`` (used when complete, else finite differences, see :func:`velocity`).
    fps : float
        Frame rate, 1/s.
    dims : list of str
        Position columns.
    min_speed : float
        Turning rates are NaN where the speed (in the x-y plane for ``turning_rate``) at
        either end of the difference is at or below this (position unit per s): a still
        fish has no heading. With finite-difference velocities, the first and last two
        frames of a run mix one-sided and central differences and under-read the turning
        rate (by up to half at a run's first and last frame).

    Returns
    -------
    DataFrame
        Sorted by ``id, frame``: ``frame, time_s`` (s), ``id``, the positions, ``v<dim>``,
        ``speed`` (unit/s), ``acceleration`` (unit/s^2, magnitude of dv/dt),
        ``tangential_acceleration`` (unit/s^2, d speed/dt), ``turning_rate`` (deg/s, signed,
        heading in the x-y plane), for 3D also ``turning_rate_3d`` (deg/s, unsigned) and
        ``depth`` (= z), and ``observed``.
    """
    t, _ = track_table(tracks, fps, dims)
    vcols = [f"v{d}" for d in dims]
    v = t[vcols].to_numpy(float)
    prev, nxt, steps = _neighbours(t)
    speed = np.linalg.norm(v, axis=1)
    acc = _derivative(v, prev, nxt, steps, fps)
    out = t[["frame", "time_s", "id", *dims, *vcols]].copy()
    out["speed"] = speed
    out["acceleration"] = np.linalg.norm(acc, axis=1)
    out["tangential_acceleration"] = _derivative(speed, prev, nxt, steps, fps)
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.degrees(1.0) * fps / steps
    for name, k, signed in [("turning_rate", 2, True), ("turning_rate_3d", 3, False)]:
        if k > len(dims):
            continue
        a, b = v[prev, :k], v[nxt, :k]
        still = (np.linalg.norm(a, axis=1) <= min_speed) | (np.linalg.norm(b, axis=1) <= min_speed)
        turn = _angle(a, b, signed) * scale
        turn[still | (steps == 0)] = np.nan
        out[name] = turn
    if "z" in dims:
        out["depth"] = t["z"].to_numpy(float)
    out["observed"] = t["observed"].to_numpy()
    return out


def distance_to_walls(positions: pd.DataFrame, tank: dict[str, tuple[float, float]]) -> np.ndarray:
    """Distance from each position to the nearest wall of an axis-aligned tank box.

    Parameters
    ----------
    positions : DataFrame
        Position columns named as the keys of ``tank``.
    tank : dict
        Axis -> ``(low, high)`` bounds, in the position unit. Give only the axes whose
        faces count as walls (e.g. ``x, y`` for the side walls, add ``z`` for floor and
        surface).

    Returns
    -------
    ndarray
        Distance (position unit), negative outside the box.
    """
    d = [
        np.minimum(positions[a].to_numpy(float) - lo, hi - positions[a].to_numpy(float))
        for a, (lo, hi) in tank.items()
    ]
    return np.min(d, axis=0) if d else np.full(len(positions), np.inf)


def summarize(
    tracks: pd.DataFrame,
    n_frames: int,
    fps: float,
    dims: list[str],
    *,
    tank: dict[str, tuple[float, float]] | None = None,
    wall_distance: float | None = None,
) -> pd.DataFrame:
    """Per-fish summary.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id`` and position columns ``dims`` (mm for 3D, px for 2D); optional
        velocity (``v<dim>``) and quality (``n_views`` or ``coasting``) columns.
    n_frames : int
        Frames in the recording (for coverage).
    fps : float
        Frame rate, 1/s.
    dims : list of str
        Position columns, e.g. ``["x", "y", "z"]``.
    tank : dict, optional
        Axis -> ``(low, high)`` box bounds in the position unit (see
        :func:`distance_to_walls`); with ``wall_distance``, adds the time near the walls.
    wall_distance : float, optional
        A fish closer than this to a wall (position unit) is "near the walls".

    Returns
    -------
    DataFrame
        One row per id: ``id, frames, first_frame, last_frame``, ``coverage`` (fraction of
        the recording's frames with a position), ``observed_coverage`` (fraction with a
        measured, not interpolated, position), ``path_length`` (unit, sum of steps between
        consecutive frames), ``mean_speed, median_speed, max_speed`` (unit/s, from the
        ``speed`` of :func:`kinematics`), ``max_gap_frames``; for 3D ``mean_depth`` (mean z);
        with a tank, ``time_near_walls_s`` (s) and ``near_walls_fraction``.
    """
    kin = kinematics(tracks, fps, dims) if len(tracks) else pd.DataFrame(columns=["id"])
    rows = []
    for fid, g in kin.groupby("id", sort=True):
        f = g["frame"].to_numpy()
        pos = g[dims].to_numpy(float)
        consecutive = np.diff(f) == 1
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)[consecutive]
        gaps = np.diff(f) - 1
        speed = g["speed"].dropna()
        row = {
            "id": int(fid),
            "frames": int(len(f)),
            "first_frame": int(f[0]),
            "last_frame": int(f[-1]),
            "coverage": len(f) / max(n_frames, 1),
            "observed_coverage": float(g["observed"].sum()) / max(n_frames, 1),
            "path_length": float(steps.sum()),
            "mean_speed": float(speed.mean()) if len(speed) else np.nan,
            "median_speed": float(speed.median()) if len(speed) else np.nan,
            "max_speed": float(speed.max()) if len(speed) else np.nan,
            "max_gap_frames": int(gaps.max()) if len(gaps) else 0,
        }
        if "z" in dims:
            row["mean_depth"] = float(g["z"].mean())
        if tank and wall_distance is not None:
            near = distance_to_walls(g, tank) < wall_distance
            row["time_near_walls_s"] = float(near.sum()) / fps
            row["near_walls_fraction"] = float(near.mean())
        rows.append(row)
    return pd.DataFrame(rows)


def _kind(kind: str) -> tuple[list[str], str, str | None]:
    """Position columns, unit and view of an export kind (``tracks3d``, ``tracks2d/<view>``)."""
    if kind == "tracks3d":
        return ["x", "y", "z"], "mm", None
    if kind == "tracksplane":  # monocular tracks on the tank plane (zf3d.planar)
        return ["x", "y"], "mm", None
    head, _, view = kind.partition("/")
    if head == "tracks2d" and view and "/" not in view:
        return ["x", "y"], "px", view
    raise ValueError(
        f"export kind {kind!r}: expected 'tracks3d', 'tracksplane' or 'tracks2d/<view>'"
    )


def export_paths(out_dir: str | Path, kind: str) -> dict[str, Path]:
    """The files :func:`write_exports` writes for ``kind`` under ``out_dir``.

    Parameters
    ----------
    out_dir : str or Path
        The experiment's result folder (``OUT``).
    kind : str
        ``"tracks3d"`` or ``"tracks2d/<view>"``: the CSV's path below ``OUT`` without
        ``.csv``.

    Returns
    -------
    dict
        ``parquet``, ``kinematics_parquet``, ``kinematics_csv``, ``netcdf`` -> path, e.g.
        ``OUT/tracks3d.parquet``, ``OUT/tracks3d.kinematics.parquet``,
        ``OUT/tracks3d.kinematics.csv``, ``OUT/tracks3d.nc``; for 3D also ``ply``
        (``OUT/tracks3d.ply``, :func:`zf3d.view3d.write_ply`).
    """
    dims, _, _ = _kind(kind)
    stem = Path(out_dir) / kind
    paths = {
        "parquet": stem.with_name(stem.name + ".parquet"),
        "kinematics_parquet": stem.with_name(stem.name + ".kinematics.parquet"),
        "kinematics_csv": stem.with_name(stem.name + ".kinematics.csv"),
        "netcdf": stem.with_name(stem.name + ".nc"),
    }
    if "z" in dims:  # 3D: the trajectories as an Open3D line set
        paths["ply"] = stem.with_name(stem.name + ".ply")
    return paths


def _meta_units(meta: dict) -> dict[str, str]:
    """Units from a stage's ``.meta.yaml`` (``{"x,y,z": "mm", ...}``), one entry per column."""
    units = {}
    for key, unit in (meta.get("units") or {}).items():
        for col in str(key).split(","):
            units[col.strip()] = str(unit)
    return units


def _confidence(table: pd.DataFrame, n_cameras: int | None) -> np.ndarray:
    """Confidence in [0, 1] per row: 0 when interpolated; 3D: views used / cameras;
    2D: 1 / fish sharing the blob; else 1."""
    obs = table["observed"].to_numpy(bool)
    if "n_views" in table.columns:
        n = table["n_views"].to_numpy(float)
        c = n / max(n_cameras or 0, np.nanmax(n, initial=1.0), 1.0)
    elif "n_in_blob" in table.columns:
        c = 1.0 / np.maximum(table["n_in_blob"].to_numpy(float), 1.0)
    else:
        c = np.ones(len(table))
    return np.where(obs, np.clip(c, 0.0, 1.0), 0.0)


def write_exports(
    tracks: pd.DataFrame,
    out_dir: str | Path,
    kind: str,
    fps: float,
    meta: dict | None = None,
    *,
    n_frames: int | None = None,
    min_speed: float = 0.0,
) -> list[Path]:
    """Write the analysis-ready exports of one track table.

    Parameters
    ----------
    tracks : DataFrame
        The stage's table as read from ``OUT/<kind>.csv``: ``tracks3d`` (``frame, id, x, y,
        z`` mm, ``vx, vy, vz`` mm/s, ``sigma_mm, n_views, reproj_px``...) or
        ``tracks2d/<view>`` (``frame, id, x, y`` px, ``major, minor, angle, n_in_blob,
        coasting``).
    out_dir : str or Path
        The experiment's result folder.
    kind : str
        ``"tracks3d"`` or ``"tracks2d/<view>"``.
    fps : float
        Frame rate, 1/s.
    meta : dict, optional
        The stage's metadata (``tracks3d.meta.yaml``: ``frame``, ``frame_description``,
        ``units``, ``views``...), stored in the Parquet metadata and netCDF attributes.
    n_frames : int, optional
        Frames in the recording: the netCDF time axis covers them all.
    min_speed : float
        See :func:`kinematics`.

    Returns
    -------
    list of Path
        The files written (see :func:`export_paths`), each atomically.
    """
    from zf3d.io.movement import to_movement_dataset, write_netcdf
    from zf3d.io.parquet import write_parquet

    meta = dict(meta or {})
    dims, unit, view = _kind(kind)
    paths = export_paths(out_dir, kind)
    table, source = track_table(tracks, fps, dims)
    kin = kinematics(table, fps, dims, min_speed=min_speed)
    frame = meta.get("frame") or (f"image:{view}" if view else None)
    common = {"kind": kind, "fps": float(fps), "frame": frame, "position_unit": unit}
    if view:
        common["view"] = view
    units = {**_meta_units(meta), **units_for(table.columns, unit)}
    info = {
        **common,
        "velocity": "smoother (vx, vy, vz of the stage)"
        if source == "columns"
        else "finite differences per id over consecutive frames",
        "columns": COLUMNS,
        "source_meta": meta,
    }
    write_parquet(table, paths["parquet"], units, info)
    write_parquet(kin, paths["kinematics_parquet"], units_for(kin.columns, unit), info)
    write_table(kin, paths["kinematics_csv"])

    table = table.assign(confidence=_confidence(table, len(meta.get("views") or []) or None))
    extra = {"observed": "observed"}
    per_row = ("sigma_mm", *COV_COLUMNS, "reproj_px", "n_views", "n_in_blob")
    extra.update({c: c for c in per_row if c in table})
    ds = to_movement_dataset(
        table,
        fps,
        dims,
        confidence="confidence",
        extra=extra,
        n_frames=n_frames,
        space_unit=unit,
        attrs={
            **{k: v for k, v in common.items() if k != "fps"},
            "reference_frame": meta.get("frame_description") or frame,
            "confidence_definition": "0 where interpolated; else views used / cameras (3D) "
            "or 1 / fish sharing the blob (2D)",
        },
    )
    for name in ("sigma_mm", *COV_COLUMNS, "reproj_px"):
        if name in ds:
            ds[name].attrs["units"] = units[name]
    write_netcdf(ds, paths["netcdf"])
    if "ply" in paths:
        from zf3d.view3d import write_ply

        write_ply(table, paths["ply"])
    log.info(
        "exported %s: %d rows, %d ids -> %s",
        kind,
        len(table),
        table["id"].nunique(),
        ", ".join(p.name for p in paths.values()),
    )
    return list(paths.values())


def trajectory_figure(
    tracks: pd.DataFrame, path: str | Path, dims: list[str], unit: str, dpi: int = 110
) -> None:
    """Trajectories per id: x-y (and x-z, y-z for 3D) projections, one colour per fish.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id`` and positions ``dims``.
    path : str or Path
        Destination PNG, written atomically.
    dims : list of str
        Position columns; with ``z``, three projections.
    unit : str
        Position unit for the axis labels (``mm`` or ``px``).
    dpi : int
        Figure resolution.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [("x", "y"), ("x", "z"), ("y", "z")] if "z" in dims else [("x", "y")]
    fig, axes = plt.subplots(1, len(pairs), figsize=(5 * len(pairs), 4.6), squeeze=False)
    cmap = plt.get_cmap("tab10" if tracks["id"].nunique() <= 10 else "tab20")
    for ax, (a, b) in zip(axes[0], pairs, strict=True):
        for i, (fid, g) in enumerate(tracks.groupby("id")):
            g = g.sort_values("frame")
            ax.plot(g[a], g[b], lw=0.8, color=cmap(i % cmap.N), label=f"id {fid}")
        ax.set_xlabel(f"{a} ({unit})")
        ax.set_ylabel(f"{b} ({unit})")
        ax.set_aspect("equal", adjustable="datalim")
        if (b == "y" and unit == "px") or b == "z":
            ax.invert_yaxis()  # image rows and depth (camera z) grow downwards
        ax.set_title(f"{a}-{b}")
    axes[0][0].legend(fontsize=7, loc="best", ncol=2)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)

"""Tracks as a ``movement`` poses dataset (xarray), saved as netCDF.

The layout is the one ``movement`` (neuroinformatics-unit/movement, >= 0.13) builds and
validates (``movement.validators.datasets.ValidPosesInputs``):

- ``position``: dims ``(time, space, keypoints, individuals)``, float, in ``space_unit``;
  NaN where a fish has no position;
- ``confidence``: dims ``(time, keypoints, individuals)``, in [0, 1], NaN where no position;
- coordinates ``time`` (s, ``frame / fps``, frame 0 at t = 0), ``space`` (``x, y[, z]``),
  ``keypoints`` (one: ``centroid``), ``individuals`` (``id_<id>``);
- attributes ``source_software`` (``zf3d``), ``ds_type`` (``poses``), ``fps``,
  ``time_unit`` (``seconds``), plus zf3d's own (``space_unit``, ``reference_frame``, ...).

``movement`` reads it with ``xarray.open_dataset(path)`` (its napari loader then calls
``ValidPosesInputs.validate(ds)``); its third-party loaders (``load_dataset``) do not cover
netCDF because netCDF is its own format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.errors import Zf3dError
from zf3d.io.tables import atomic_path

DIMS = ("time", "space", "keypoints", "individuals")
KEYPOINT = "centroid"
SOURCE_SOFTWARE = "zf3d"


def individual_name(fish_id: int) -> str:
    """Name of fish ``fish_id`` on the ``individuals`` axis (``id_<id>``, movement's default)."""
    return f"id_{int(fish_id)}"


def to_movement_dataset(
    tracks: pd.DataFrame,
    fps: float,
    dims: list[str],
    *,
    confidence: str | None = None,
    extra: dict[str, str] | None = None,
    n_frames: int | None = None,
    space_unit: str = "mm",
    attrs: dict | None = None,
):
    """Build a ``movement`` poses dataset from a long table of tracks.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id`` and the position columns ``dims``; one row per frame and id.
    fps : float
        Frame rate, 1/s (> 0); ``time = frame / fps``.
    dims : list of str
        Position columns, ``["x", "y"]`` or ``["x", "y", "z"]``, in ``space_unit``.
    confidence : str, optional
        Column with a per-point confidence in [0, 1]; default 1 where a position exists.
    extra : dict, optional
        Data-variable name -> column of ``tracks``, added with dims
        ``(time, keypoints, individuals)`` (bool columns stay bool, others float with NaN
        where no row).
    n_frames : int, optional
        Frames in the recording; the time axis covers ``0 .. max(n_frames, last frame + 1) - 1``.
    space_unit : str
        Unit of the positions (``mm`` or ``px``), stored as attributes.
    attrs : dict, optional
        More dataset attributes (None values are dropped; netCDF cannot hold them).

    Returns
    -------
    xarray.Dataset
        The poses dataset described in the module docstring.
    """
    import xarray as xr

    if not fps or fps <= 0:
        raise Zf3dError(f"fps {fps!r}: the frame rate must be positive to build a time axis")
    if len(dims) not in (2, 3):
        raise Zf3dError(f"position columns {dims}: movement needs 2 or 3 spatial dimensions")
    t = tracks.dropna(subset=list(dims))
    if t.duplicated(["frame", "id"]).any():
        raise Zf3dError("tracks: more than one row for a frame and id; expected one")
    frame = t["frame"].to_numpy(np.int64)
    if len(frame) and frame.min() < 0:
        raise Zf3dError(f"tracks: negative frame {frame.min()}; frames are 0-based")
    n_time = max(int(n_frames or 0), int(frame.max()) + 1 if len(frame) else 0)
    ids = np.unique(t["id"].to_numpy(np.int64))
    col = np.searchsorted(ids, t["id"].to_numpy(np.int64))
    shape = (n_time, 1, len(ids))

    position = np.full((n_time, len(dims), 1, len(ids)), np.nan)
    position[frame, :, 0, col] = t[list(dims)].to_numpy(float)
    conf = np.full(shape, np.nan)
    conf[frame, 0, col] = t[confidence].to_numpy(float) if confidence else 1.0

    point_dims = (DIMS[0], DIMS[2], DIMS[3])
    data_vars = {
        "position": (
            DIMS,
            position,
            {"units": space_unit, "long_name": "fish centroid position"},
        ),
        "confidence": (
            point_dims,
            conf,
            {"long_name": "confidence of the position, 0..1 (0 = not observed)"},
        ),
    }
    for name, column in (extra or {}).items():
        values = t[column].to_numpy()
        if values.dtype == bool:
            arr = np.zeros(shape, bool)
        else:
            arr, values = np.full(shape, np.nan), values.astype(float)
        arr[frame, 0, col] = values
        data_vars[name] = (point_dims, arr, {"source_column": column})

    dataset_attrs = {
        "source_software": SOURCE_SOFTWARE,
        "ds_type": "poses",
        "fps": float(fps),
        "time_unit": "seconds",
        "space_unit": space_unit,
        **(attrs or {}),
    }
    return xr.Dataset(
        data_vars=data_vars,
        coords={
            "time": ("time", np.arange(n_time) / float(fps), {"units": "s"}),
            "space": list(dims),
            "keypoints": [KEYPOINT],
            "individuals": [individual_name(i) for i in ids],
        },
        attrs={k: _attr(v) for k, v in dataset_attrs.items() if v is not None},
    )


def _attr(value):
    """A netCDF-storable attribute value (numbers, strings, lists of them)."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int | float | str | np.number):
        return value
    if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
        return list(value)
    if isinstance(value, list | tuple) and all(isinstance(v, int | float) for v in value):
        return np.asarray(value)
    return str(value)


def write_netcdf(ds, path: str | Path) -> Path:
    """Write ``ds`` to netCDF-4 (engine ``h5netcdf``, zlib-compressed variables) atomically.

    Any netCDF-4 reader opens it (``xarray.open_dataset`` with engine ``netcdf4`` or
    ``h5netcdf``, ``ncdump``).

    Parameters
    ----------
    ds : xarray.Dataset
        A dataset, e.g. from :func:`to_movement_dataset`.
    path : str or Path
        Destination ``.nc`` file.

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    encoding = {
        name: {"zlib": True, "complevel": 4}
        for name, var in ds.data_vars.items()
        if var.dtype.kind == "f"
    }
    with atomic_path(path) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf", encoding=encoding)
    return path


def read_netcdf(path: str | Path):
    """Read a netCDF poses dataset into memory (the file is closed on return).

    Parameters
    ----------
    path : str or Path
        A ``.nc`` file written by :func:`write_netcdf`.

    Returns
    -------
    xarray.Dataset
        The dataset, loaded.
    """
    import xarray as xr

    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found")
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    missing = {"position", "confidence"} - set(ds.data_vars)
    if missing or set(DIMS) - set(ds.dims):
        raise Zf3dError(
            f"{path}: not a movement poses dataset (needs variables position, confidence "
            f"and dims {', '.join(DIMS)})"
        )
    return ds

"""Parquet tables with units: per-column ``unit`` field metadata and a ``zf3d`` schema entry.

A table written by :func:`write_parquet` reads back with plain ``pandas.read_parquet`` (same
columns, dtypes and values); :func:`read_parquet` also returns the units and metadata.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

from zf3d.errors import Zf3dError
from zf3d.io.tables import atomic_path

#: Schema-metadata key holding the zf3d metadata (JSON).
META_KEY = b"zf3d"


def write_parquet(
    df: pd.DataFrame,
    path: str | Path,
    units: dict[str, str] | None = None,
    meta: dict | None = None,
) -> Path:
    """Write ``df`` as Parquet atomically, with units in the schema.

    Parameters
    ----------
    df : DataFrame
        The table; its index is not written.
    path : str or Path
        Destination ``.parquet`` file.
    units : dict, optional
        Column name -> unit string (``"mm"``, ``"px/s"``, ``"deg/s"``...). Stored as the
        field metadata ``unit`` of that column and in the schema metadata.
    meta : dict, optional
        Anything JSON-serialisable (paths and other objects are stored as strings), stored
        under the schema-metadata key ``zf3d`` together with the units.

    Returns
    -------
    Path
        ``path``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    units = {k: v for k, v in (units or {}).items() if k in df.columns}
    table = pa.Table.from_pandas(df, preserve_index=False)
    fields = [
        f.with_metadata({"unit": units[f.name]}) if f.name in units else f for f in table.schema
    ]
    schema_meta = dict(table.schema.metadata or {})
    schema_meta[META_KEY] = json.dumps({"units": units, **(meta or {})}, default=str).encode()
    table = pa.Table.from_arrays(table.columns, schema=pa.schema(fields, metadata=schema_meta))
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def read_parquet(path: str | Path) -> tuple[pd.DataFrame, dict[str, str], dict]:
    """Read a table written by :func:`write_parquet`.

    Parameters
    ----------
    path : str or Path
        A ``.parquet`` file.

    Returns
    -------
    df : DataFrame
        The table.
    units : dict
        Column name -> unit, from the field metadata.
    meta : dict
        The ``zf3d`` schema metadata (without ``units``); empty for a foreign file.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found")
    table = pq.read_table(path)
    units = {
        f.name: f.metadata[b"unit"].decode()
        for f in table.schema
        if f.metadata and b"unit" in f.metadata
    }
    raw = (table.schema.metadata or {}).get(META_KEY)
    meta = json.loads(raw) if raw else {}
    meta.pop("units", None)
    return table.to_pandas(), units, meta

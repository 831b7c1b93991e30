"""Tables in, tables out: CSV files with checked columns, written atomically."""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.errors import Zf3dError
from zf3d.io.experiment import one_line, short

TRACKS2D_COLUMNS = ["frame", "id", "x", "y", "major", "minor", "angle"]
TRACKS3D_COLUMNS = ["frame", "id", "x", "y", "z"]
DETECTION_COLUMNS = ["frame", "x", "y"]
# Optional detection columns: NaN allowed (no size, not flagged), inf never.
DETECTION_OPTIONAL = ["major", "minor", "angle", "occluded"]
MAX_FRAME = 2**31 - 1  # frame numbers beyond this overflow downstream integer arrays
#: The six entries of a 3D position's covariance (mm^2) as table columns: name -> (row, col).
COV_COLUMNS = {
    "cov_xx": (0, 0),
    "cov_xy": (0, 1),
    "cov_xz": (0, 2),
    "cov_yy": (1, 1),
    "cov_yz": (1, 2),
    "cov_zz": (2, 2),
}


def covariance_matrices(table: pd.DataFrame) -> np.ndarray:
    """The :data:`COV_COLUMNS` of a table as symmetric matrices, shape (n_rows, 3, 3)."""
    cov = np.empty((len(table), 3, 3))
    for name, (i, j) in COV_COLUMNS.items():
        cov[:, i, j] = cov[:, j, i] = table[name].to_numpy(float)
    return cov


def covariance_columns(cov: np.ndarray) -> dict[str, np.ndarray]:
    """Matrices (n, 3, 3) to the :data:`COV_COLUMNS` (name -> array of shape (n,))."""
    return {name: cov[:, i, j] for name, (i, j) in COV_COLUMNS.items()}


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it into place only on success.

    A failure leaves no partial file behind and any existing file untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp makes the file private (0600): give it the permissions any new file gets
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_table(df: pd.DataFrame, path: str | Path, header: str | None = None) -> None:
    """Write ``df`` as CSV atomically; ``header`` lines are written first as ``# ...`` comments."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        if header:
            for line in header.strip().splitlines():
                fh.write(f"# {line}\n")
        df.to_csv(fh, index=False, float_format="%.4f")


def read_table(path: str | Path, required: list[str]) -> pd.DataFrame:
    """Read a CSV (``#`` comment lines allowed) and check it has ``required`` columns.

    A required ``frame`` column must hold whole numbers >= 0 (every zf3d table counts
    frames from 0); it is returned as int64.

    Raises
    ------
    Zf3dError
        Not a CSV table (syntax, encoding, a row with more values than the header), missing
        columns, or a bad frame number; the message names the file and the 1-based data row
        (comment lines and the header not counted).
    """
    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found")
    try:
        with warnings.catch_warnings():
            # pandas only warns when a row has more values than the header (and drops them)
            warnings.simplefilter("error", pd.errors.ParserWarning)
            # index_col=False: else such rows silently shift every value one column left
            df = pd.read_csv(path, comment="#", index_col=False, skipinitialspace=True)
    except pd.errors.ParserWarning as exc:
        raise Zf3dError(
            f"{path}: a row has more values than the header has columns "
            f"({one_line(','.join(map(str, _columns_of(path))), 120)}); remove the extra values "
            "or name them"
        ) from exc
    except ValueError as exc:  # ParserError, EmptyDataError, UnicodeDecodeError
        raise Zf3dError(f"{path}: not a readable CSV table ({one_line(exc, 150)})") from exc
    missing = [c for c in required if c not in df.columns]
    if missing:
        have = one_line(",".join(map(str, df.columns)), 120)
        raise Zf3dError(
            f"{path}: missing column(s) {', '.join(missing)}; expected at least "
            f"{','.join(required)} (have {have})"
        )
    if "frame" in required:
        df["frame"] = _frames(df["frame"], path)
    return df


def _columns_of(path: Path) -> list[str]:
    # the header as pandas sees it, for the message about too many values
    return list(pd.read_csv(path, comment="#", nrows=0, skipinitialspace=True).columns)


def _numeric(col: pd.Series, name: str, path: Path, fix: str) -> np.ndarray:
    """``col`` as floats (NaN where empty); a text value is a one-line error."""
    num = pd.to_numeric(col, errors="coerce")
    if not pd.api.types.is_numeric_dtype(col):
        bad = (num.isna() & col.notna()).to_numpy()
        # pandas reads "nan", "NaN", "inf" as numbers already; anything else is text
        if bad.any():
            i = _first(bad)
            raise Zf3dError(
                f"{path}: row {i + 1}: {name} is {_show(col.iloc[i])}, not a number; {fix}"
            )
    return num.to_numpy(np.float64)


def _show(value) -> str:
    # a table cell for a message: numbers as Python numbers (not np.float64(...))
    return short(value.item() if isinstance(value, np.generic) else value, 40)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def _frames(col: pd.Series, path: Path) -> np.ndarray:
    """A ``frame`` column as int64: whole numbers in 0..MAX_FRAME."""
    fix = "frames are whole numbers counted from 0"
    f = _numeric(col, "frame", path, fix)
    checks = (
        (np.isnan(f), "is empty or NaN"),
        (np.isinf(f), "is infinite"),
        (np.isfinite(f) & (f != np.round(f)), "is not a whole number"),
        (f < 0, "is negative"),
        (f > MAX_FRAME, f"exceeds {MAX_FRAME}"),
    )
    for bad, what in checks:
        if bad.any():
            i = _first(bad)
            raise Zf3dError(
                f"{path}: row {i + 1}: frame {what} ({_show(col.iloc[i])}); {fix}; "
                "fix or remove the row"
            )
    return f.astype(np.int64)


def read_detections(path: str | Path, image_size: tuple[int, int] | None = None) -> pd.DataFrame:
    """Read and check a detections table, ``detections/<view>.csv``.

    Parameters
    ----------
    path : str or Path
        CSV with ``frame, x, y`` (px; origin at the centre of the top-left pixel) and
        optionally ``major, minor`` (px), ``angle`` (deg), ``occluded`` (0/1); other
        columns are kept as read.
    image_size : (int, int), optional
        ``(width, height)`` of the view's images, px (e.g.
        :meth:`zf3d.io.experiment.Experiment.image_size`); when given, every detection
        must lie on the image. Without it only negative coordinates are off any image.

    Returns
    -------
    DataFrame
        ``frame`` int64 >= 0; ``x, y`` finite floats; ``major, minor, angle, occluded``
        (when present) floats, NaN where empty (``occluded`` empty = 0).

    Raises
    ------
    Zf3dError
        One line naming the file, the 1-based data row, the value and the fix: no rows,
        a text, NaN or infinite ``frame, x, y``, a negative or fractional frame, a point
        off the image, an infinite or negative optional value.
    """
    path = Path(path)
    df = read_table(path, DETECTION_COLUMNS)
    if len(df) == 0:
        raise Zf3dError(f"{path}: no detections (only a header); add rows frame,x,y or remove it")
    fill = "remove the row or fill it"
    lo = -0.5  # the image's edge: pixel centres are 0 .. size - 1
    w, h = image_size if image_size is not None else (0, 0)
    for name, size in (("x", w), ("y", h)):
        v = _numeric(df[name], name, path, fill)
        if not np.isfinite(v).all():
            i = _first(~np.isfinite(v))
            what = "empty or NaN" if np.isnan(v[i]) else f"{v[i]:g}"
            raise Zf3dError(f"{path}: row {i + 1}: {name} is {what}; {fill}")
        if (v < lo).any():
            i = _first(v < lo)
            raise Zf3dError(
                f"{path}: row {i + 1}: {name} = {v[i]:g} px is off the image (< -0.5); "
                "coordinates are px from the top-left pixel's centre; fix or remove the row"
            )
        if size > 0 and (v > size - 0.5).any():
            i = _first(v > size - 0.5)
            raise Zf3dError(
                f"{path}: row {i + 1}: {name} = {v[i]:g} px is off the {w} x {h} px image "
                f"(> {size - 0.5:g}); fix or remove the row, or check the view's image size"
            )
        df[name] = v
    for name in DETECTION_OPTIONAL:
        if name not in df.columns:
            continue
        v = _numeric(df[name], name, path, "give a number or leave it empty")
        bad = np.isinf(v) | ((v < 0) if name in ("major", "minor", "occluded") else False)
        if bad.any():
            i = _first(bad)
            need = "must be >= 0" if np.isfinite(v[i]) else "is infinite"
            raise Zf3dError(
                f"{path}: row {i + 1}: {name} = {v[i]:g} {need}; give a number or leave it empty"
            )
        df[name] = np.nan_to_num(v, nan=0.0) if name == "occluded" else v
    return df

"""Tables in, tables out: CSV files with checked columns, written atomically."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pandas as pd

from zf3d.errors import Zf3dError

TRACKS2D_COLUMNS = ["frame", "id", "x", "y", "major", "minor", "angle"]
TRACKS3D_COLUMNS = ["frame", "id", "x", "y", "z"]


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
    """Read a CSV (``#`` comment lines allowed) and check it has ``required`` columns."""
    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found")
    try:
        df = pd.read_csv(path, comment="#")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise Zf3dError(f"{path}: not a readable CSV table ({exc})") from exc
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise Zf3dError(
            f"{path}: missing column(s) {', '.join(missing)}; expected at least "
            f"{','.join(required)} (have {','.join(map(str, df.columns))})"
        )
    return df

"""Per-experiment summary table and trajectory figure from the final tracks."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.io.tables import atomic_path

log = logging.getLogger(__name__)


def summarize(tracks: pd.DataFrame, n_frames: int, fps: float, dims: list[str]) -> pd.DataFrame:
    """Per-fish summary.

    Parameters
    ----------
    tracks : DataFrame
        ``frame, id`` and position columns ``dims`` (mm for 3D, px for 2D).
    n_frames : int
        Frames in the recording (for coverage).
    fps : float
        Frame rate, 1/s.
    dims : list of str
        Position columns, e.g. ``["x", "y", "z"]``.

    Returns
    -------
    DataFrame
        One row per id: ``id, frames, first_frame, last_frame, coverage`` (fraction of the
        recording's frames with a position), ``path_length``, ``mean_speed`` (units per s),
        ``max_gap_frames``.
    """
    rows = []
    for fid, g in tracks.dropna(subset=dims).groupby("id"):
        g = g.sort_values("frame")
        f = g["frame"].to_numpy()
        pos = g[dims].to_numpy(float)
        consecutive = np.diff(f) == 1
        steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)[consecutive]
        gaps = np.diff(f) - 1
        rows.append(
            {
                "id": int(fid),
                "frames": int(len(f)),
                "first_frame": int(f[0]),
                "last_frame": int(f[-1]),
                "coverage": len(f) / max(n_frames, 1),
                "path_length": float(steps.sum()),
                "mean_speed": float(steps.mean() * fps) if len(steps) else np.nan,
                "max_gap_frames": int(gaps.max()) if len(gaps) else 0,
            }
        )
    return pd.DataFrame(rows)


def trajectory_figure(
    tracks: pd.DataFrame, path: str | Path, dims: list[str], unit: str, dpi: int = 110
) -> None:
    """Trajectories per id: x-y (and x-z, y-z for 3D) projections, one colour per fish."""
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

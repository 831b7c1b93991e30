"""A self-contained HTML quality-control report per experiment (figures embedded).

Sections: summary; calibration (per-camera RMS, the calibration QC figure); observations
per frame against the known number of fish (alone / merged / coasting, per view); identity
decisions at every crossing with their motion-cost margins (:func:`zf3d.stitch.identity_
decisions`); trajectories (top and side projections in 3D); speed and turning histograms
with the fitted motion model (:mod:`zf3d.motion`); evaluation metrics when the experiment
has ground truth.

The report is one HTML file: the PNG figures are base64 ``data:`` URIs and the style is
inline, so it can be mailed or archived alone. :func:`build_report` takes tables and dicts
and returns the HTML text; reading the results folder is :func:`zf3d.cli`'s job.
"""

from __future__ import annotations

import base64
import html
import io
import logging
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from zf3d.errors import Zf3dError

log = logging.getLogger(__name__)

MARGIN_UNSURE = 2.0  # nats: identity decisions below this margin are listed as unsure
MAX_LISTED = 15  # unsure decisions listed per view

STYLE = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
h1{margin-bottom:0}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.5em 0;font-size:90%}
td,th{border:1px solid #ccc;padding:.2em .6em;text-align:right}th{background:#f2f2f2}
img{max-width:100%;border:1px solid #eee}.wide{overflow-x:auto}.note{color:#666;font-size:90%}
"""

# Counts the figures the browser decoded (a headless browser test reads it from the DOM).
SCRIPT = """
window.addEventListener("load", function () {
  var im = Array.prototype.slice.call(document.images);
  document.body.setAttribute("data-figures", String(im.length));
  document.body.setAttribute("data-figures-loaded",
    String(im.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length));
});
"""


def _png(fig) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()


def _png_via(write: Callable[[Path], None]) -> bytes:
    """PNG bytes of a figure function that writes to a path."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "figure.png"
        write(path)
        return path.read_bytes()


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<p><img alt="{html.escape(alt)}" src="data:image/png;base64,{data}"></p>'


def _table(df: pd.DataFrame, index: bool = False) -> str:
    t = df.to_html(index=index, float_format=lambda v: f"{v:.3f}", border=0, na_rep="-")
    return f'<div class="wide">{t}</div>'  # wide tables scroll, the page does not


def observation_figure(tracks2d: dict[str, pd.DataFrame], n_fish: int):
    """Per view and frame: fish alone in a blob, in a merged blob, coasting (stacked).

    Parameters
    ----------
    tracks2d : dict of str to DataFrame
        View name to its 2D track table (``frame, id, n_in_blob, coasting``).
    n_fish : int
        The known number of fish (drawn as a line).

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = list(tracks2d)
    fig, axes = plt.subplots(len(views), 1, figsize=(10, 2.2 * len(views) + 0.6), squeeze=False)
    for ax, v in zip(axes[:, 0], views, strict=True):
        t = tracks2d[v]
        coast = t["coasting"].astype(bool).to_numpy()
        n_in = t["n_in_blob"].to_numpy()
        kinds = {"alone": (n_in == 1) & ~coast, "merged": (n_in > 1) & ~coast, "coasting": coast}
        frames = np.sort(t["frame"].unique())
        counts = [
            pd.Series(m.astype(int))
            .groupby(t["frame"].to_numpy())
            .sum()
            .reindex(frames, fill_value=0)
            for m in kinds.values()
        ]
        ax.stackplot(frames, *counts, labels=list(kinds), colors=["#4c9a2a", "#e8a33d", "#c0392b"])
        ax.axhline(n_fish, color="k", lw=0.8, ls="--", label=f"{n_fish} fish")
        ax.set_ylabel(f"{v}: fish")
        ax.set_xlim(frames.min(initial=0), max(frames.max(initial=1), 1))
        ax.legend(loc="lower right", fontsize=7, ncol=4)
    axes[-1, 0].set_xlabel("frame")
    fig.tight_layout()
    return fig


def decision_figure(decisions: dict[str, pd.DataFrame]):
    """Identity-decision margins (nats) against frame, one colour per view.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 3))
    for v, d in decisions.items():
        m = d["margin"].to_numpy(float)
        shown = np.where(np.isfinite(m), m, np.nan)
        ax.plot(d["frame"], shown, "o", ms=4, label=f"{v} ({len(d)} decisions)")
    allm = np.concatenate([d["margin"].to_numpy(float) for d in decisions.values()] or [[0.0]])
    allm = allm[np.isfinite(allm)]
    if allm.size:  # a few huge margins (far-off alternatives) would flatten the rest
        ax.set_ylim(min(-5.0, allm.min() - 1), min(max(allm.max() + 1, 5.0), 30.0))
    ax.axhline(0.0, color="k", lw=0.8)
    ax.axhline(MARGIN_UNSURE, color="0.6", lw=0.8, ls="--", label=f"unsure < {MARGIN_UNSURE:g}")
    ax.set_xlabel("frame (fish alone again)")
    ax.set_ylabel("margin (nats)")
    ax.set_title("identity decisions: cost of the best other continuation minus the chosen one")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _views3d(tracks3d: pd.DataFrame, up: tuple[float, float, float]) -> str:
    """Open3D renders of the 3D trajectories, or why there are none."""
    import cv2

    from zf3d.view3d import render_views

    try:
        images = render_views(tracks3d, up=up)
    except Zf3dError as exc:
        log.warning("%s", exc)
        return f'<p class="note">No 3D views: {html.escape(str(exc))}</p>'
    row = np.hstack(list(images.values()))
    ok, png = cv2.imencode(".png", cv2.cvtColor(row, cv2.COLOR_RGB2BGR))
    names = ", ".join(images)
    return f"<p>3D views (Open3D; {names}; the grey box bounds all positions)</p>" + _img(
        png.tobytes(), "3D views"
    )


def report_runtimes(runtimes: dict[str, float]) -> str:
    """HTML line of the workflow's rule runtimes (seconds per rule log)."""
    if not runtimes:
        return ""
    items = ", ".join(f"{html.escape(k)} {v:.1f} s" for k, v in runtimes.items())
    return f'<p class="note">Runtime: {sum(runtimes.values()):.0f} s in all ({items}).</p>'


def build_report(
    name: str,
    n_fish: int,
    tracks2d: dict[str, pd.DataFrame],
    tracks3d: pd.DataFrame | None = None,
    summary: pd.DataFrame | None = None,
    calibration: dict | None = None,
    calibration_png: bytes | None = None,
    evaluation: dict | None = None,
    fps: float | None = None,
    up3d: tuple[float, float, float] = (0.0, 0.0, -1.0),
    method3d: str | None = None,
) -> str:
    """The HTML text of an experiment's report.

    Parameters
    ----------
    name : str
        Experiment name (title).
    n_fish : int
        Known number of fish.
    tracks2d : dict of str to DataFrame
        View to its 2D tracks (columns of :func:`zf3d.track2d.track`; px).
    tracks3d : DataFrame, optional
        3D tracks (``frame, id, x, y, z``, mm); None for a monocular experiment.
    summary : DataFrame, optional
        Per-fish summary table (``summary.csv``).
    calibration : dict, optional
        The parsed ``calibration.yaml``.
    calibration_png : bytes, optional
        The calibration QC figure.
    evaluation : dict, optional
        ``evaluation.json``: kind (``3d`` or a view) to metrics.
    fps : float, optional
        Frame rate, for the motion model's units.
    up3d : tuple of float
        The 3D frame's up direction, for the Open3D views (see
        :func:`zf3d.view3d.render_views`).
    method3d : str, optional
        The 3D stage's method (``link`` or ``track3d``, from ``tracks3d.meta.yaml``).

    Returns
    -------
    str
        A complete HTML document.
    """
    from zf3d import motion
    from zf3d.export import trajectory_figure
    from zf3d.stitch import identity_decisions

    parts = [f"<h1>zf3d report: {html.escape(name)}</h1>"]
    n_frames = max((int(t["frame"].max()) + 1 for t in tracks2d.values() if len(t)), default=0)
    views = ", ".join(tracks2d) or "-"
    mode = "monocular (2D)"
    if tracks3d is not None:
        mode = f"stereo (3D, fuse3d method {method3d})" if method3d else "stereo (3D)"
    parts.append(
        f'<p class="note">{n_fish} fish, {n_frames} frames'
        + (f" at {fps:g} fps" if fps else "")
        + f", views: {html.escape(views)}, {mode}.</p>"
    )

    parts.append("<h2>Summary</h2>")
    parts.append("<!--runtimes-->")  # filled by the caller, who reads the rule logs
    if summary is not None and len(summary):
        parts.append(_table(summary))
    else:
        parts.append('<p class="note">No summary table.</p>')

    if evaluation:
        parts.append("<h2>Evaluation against the ground truth</h2>")
        keys = ["mota", "motp", "rmse", "idf1", "num_switches", "num_false_positives", "num_misses"]
        # the distance at which a track point matches a true one: mm in 3D, px in 2D
        rows = [
            {
                "tracks": k,
                **{m: v.get(m) for m in keys},
                "threshold": f"{v.get('threshold', float('nan')):g} "
                + str(v.get("threshold_unit") or ("mm" if k == "3d" else "px")),
            }
            for k, v in evaluation.items()
            if isinstance(v, dict)
        ]
        parts.append(_table(pd.DataFrame(rows)))

    parts.append("<h2>Calibration</h2>")
    if calibration:
        cams = calibration.get("cameras", {})
        rows = [
            {
                "camera": c,
                "rms_px": v.get("rms_px"),
                "stereo_rms_px": v.get("stereo_rms_px"),
                "images": v.get("n_images"),
                "dropped": len(v.get("dropped") or []),
            }
            for c, v in cams.items()
        ]
        # one camera has no stereo error: no column of None
        parts.append(_table(pd.DataFrame(rows).dropna(axis=1, how="all")))
        if calibration_png:
            parts.append(_img(calibration_png, "calibration QC"))
    else:
        parts.append('<p class="note">No calibration (monocular, pixel units).</p>')

    parts.append("<h2>Observations per frame</h2>")
    parts.append(
        '<p class="note">Each fish in each frame: alone in its blob (identity observed), in a '
        "merged blob with others (identity inferred by the joint filter) or coasting (no "
        "observation).</p>"
    )
    if tracks2d:
        parts.append(_img(_png(observation_figure(tracks2d, n_fish)), "observations per frame"))

    parts.append("<h2>Crossings and identity decisions</h2>")
    decisions = {v: identity_decisions(t) for v, t in tracks2d.items() if len(t)}
    if any(len(d) for d in decisions.values()):
        parts.append(
            '<p class="note">At each crossing, the continuation kept for a fish against the '
            "best other one, by the motion link cost (nats, forward and backward "
            "constant-velocity prediction across the gap). A small or negative margin is "
            "an identity worth checking in the overlay video.</p>"
        )
        parts.append(_img(_png(decision_figure(decisions)), "identity decisions"))
        for v, d in decisions.items():
            n_unsure = int((d["margin"] < MARGIN_UNSURE).sum())
            unsure = d[d["margin"] < MARGIN_UNSURE].sort_values("margin").head(MAX_LISTED)
            listed = f" The {MAX_LISTED} least sure:" if n_unsure > MAX_LISTED else ""
            parts.append(
                f"<p>{html.escape(v)}: {len(d)} decisions, {int((d['margin'] < 0).sum())} "
                f"against the motion, {n_unsure} unsure.{listed}</p>"
            )
            if len(unsure):
                parts.append(_table(unsure))
    else:
        parts.append('<p class="note">No crossings: every fish stayed alone.</p>')

    parts.append("<h2>Trajectories</h2>")
    if tracks3d is not None and len(tracks3d):
        png = _png_via(lambda p: trajectory_figure(tracks3d, p, ["x", "y", "z"], "mm"))
        parts.append(_img(png, "3D trajectories, top and side projections"))
        parts.append(_views3d(tracks3d, up3d))
    for v, t in tracks2d.items():
        if len(t):
            png = _png_via(lambda p, t=t: trajectory_figure(t, p, ["x", "y"], "px"))
            parts.append(f"<p>{html.escape(v)} (image, px)</p>" + _img(png, f"{v} trajectories"))

    parts.append("<h2>Motion: speed and turning</h2>")
    for v, t in tracks2d.items():
        try:
            fit = motion.fit_motion(t, fps=fps)
        except Zf3dError as exc:  # too little confident motion to fit: say so, go on
            parts.append(f'<p class="note">{html.escape(v)}: no motion fit ({exc}).</p>')
            continue
        png = _png_via(lambda p, t=t, fit=fit: motion.motion_figure(t, fit, p))
        params = pd.DataFrame([motion.motion_params(fit)])
        parts.append(f"<p>{html.escape(v)}: fitted motion model</p>" + _table(params))
        parts.append(_img(png, f"{v} motion histograms"))

    body = "\n".join(parts)
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>zf3d report: {html.escape(name)}</title><style>{STYLE}</style>"
        f"<script>{SCRIPT}</script></head>\n<body>\n{body}\n</body></html>\n"
    )

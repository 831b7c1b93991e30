"""Motion parameters of the tracker estimated from the video's own tracks (paper section 4.1).

The particle filter of :mod:`zf3d.track2d` moves a fish by a step ``L ~ N(L_t, sigma_v^2)``
around the third-order prediction ``L_t`` of eq. (4)-(5) and turns it by
``theta ~ theta_t + double Gaussian`` around ``theta_t = d (delta_{t-1} - delta_{t-2})``,
eq. (6)-(7). This module measures those parameters on the confidently tracked stretches of
a 2D track table (the fish alone in its blob, not coasting), as the paper does with its
histograms and Gaussian / double-Gaussian fits:

- ``sigma_v_px``: standard deviation of the step-length residual ``L_t - L_t^pred``, with
  ``L_t^pred`` from :func:`zf3d.track2d.predict_step_length` on the last three steps (the
  tracker's own definition);
- ``turn_decay`` (``d``): least-squares slope, through the origin, of the turning angle
  ``theta_t = wrap(delta_t - delta_{t-1})`` on the tracker's predictor of it: ``theta_{t-1}``
  itself, or, where the table has the body ``bend`` (:func:`zf3d.track2d.track`),
  ``|theta_{t-1}|`` to the side the body was bent to (0 for a straight body), clipped to
  [0, 1];
- ``sigma_theta1_deg`` < ``sigma_theta2_deg`` and ``theta_mix`` (weight of the narrow
  component): maximum-likelihood (EM) fit of two zero-mean Gaussians to the turning residual
  ``theta_t - d theta_{t-1}``, the noise the tracker adds around ``theta_t``.

These five keys are the ``track2d`` config keys, so :func:`motion_params` of a fit can be
given to the tracker. Units: px, deg, frames (px/s when a frame rate is given).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from zf3d.errors import Zf3dError
from zf3d.stitch import confident
from zf3d.track2d import BEND_MIN, predict_step_length, wrap180

log = logging.getLogger(__name__)

MOTION_KEYS = ("sigma_v_px", "sigma_theta1_deg", "sigma_theta2_deg", "theta_mix", "turn_decay")
REQUIRED_COLUMNS = ["frame", "id", "x", "y", "angle", "n_in_blob", "coasting"]
MIN_STEPS = 50  # confident step residuals / turn pairs needed for a fit
PER_FISH_MIN_STEPS = 200  # a fish gets its own parameters from this many steps on
MAX_TURN_DEG = 90.0  # |theta| above this is a head / tail flip, not a turn: left out
MIN_SIGMA_DEG = 0.01  # floor of a fitted turning sigma (angles are stored to 1e-4 deg)
FIT_MARKER = "# --- fit: diagnostics of zf3d fit-motion (not track2d parameters) ---"


# ----------------------------------------------------------------------------- segments


def _as_bool(col: pd.Series) -> np.ndarray:
    """A boolean column that may have been read as text ('True' / 'False')."""
    if col.dtype == bool:
        return col.to_numpy()
    return col.astype(str).str.strip().str.lower().isin(["true", "1", "yes"]).to_numpy()


def confident_segments(tracks: pd.DataFrame, min_len: int = 10) -> pd.DataFrame:
    """Runs of consecutive frames in which a fish is isolated and observed.

    A row is confident as in :func:`zf3d.stitch.confident` (``n_in_blob == 1``, not
    coasting, no coasting fish within a body length); a segment is a run of confident
    rows of one fish on consecutive frames. Merges, coasting and missing
    frames end a segment.

    Parameters
    ----------
    tracks : pandas.DataFrame
        2D track table with at least ``frame, id, x, y, angle, n_in_blob, coasting``
        (x, y in px, angle = head direction in deg).
    min_len : int
        Shortest segment kept, frames.

    Returns
    -------
    pandas.DataFrame
        The confident rows of the kept segments, sorted by ``id, frame``, with an extra
        integer column ``segment`` (0, 1, ... over all fish).

    Raises
    ------
    Zf3dError
        A required column is missing.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in tracks.columns]
    if missing:
        raise Zf3dError(
            f"track table: missing column(s) {', '.join(missing)}; "
            f"expected {', '.join(REQUIRED_COLUMNS)} (a zf3d track2d output)"
        )
    df = tracks.sort_values(["id", "frame"], kind="stable").reset_index(drop=True)
    df = df.assign(coasting=_as_bool(df["coasting"]))
    ok = confident(df)  # the stitch's tracklet rows: alone in the blob, no lost fish near
    ok &= np.isfinite(df[["x", "y", "angle"]].to_numpy(float)).all(axis=1)
    df = df[ok].reset_index(drop=True)
    fid = df["id"].to_numpy()
    frame = df["frame"].to_numpy()
    new = np.ones(len(df), dtype=bool)
    new[1:] = (fid[1:] != fid[:-1]) | (frame[1:] != frame[:-1] + 1)
    seg = np.cumsum(new) - 1
    length = np.bincount(seg)[seg] if len(df) else np.zeros(0, dtype=np.int64)
    keep = length >= int(min_len)
    df = df[keep].reset_index(drop=True)
    _, df["segment"] = np.unique(seg[keep], return_inverse=True)
    return df


def motion_samples(
    tracks: pd.DataFrame, min_len: int = 10, max_turn_deg: float = MAX_TURN_DEG
) -> dict:
    """Step lengths, step residuals and turning angles of the confident segments.

    Parameters
    ----------
    tracks : pandas.DataFrame
        2D track table (see :func:`confident_segments`).
    min_len : int
        Shortest segment used, frames.
    max_turn_deg : float
        Turn pairs with ``|theta_t|`` or ``|theta_{t-1}|`` above this (deg) are head /
        tail flips of the ellipse and are left out of the turning statistics.

    Returns
    -------
    dict
        ``step`` (px/frame, every step), ``step_id``; ``residual`` (px/frame, step minus
        its third-order prediction from the three previous steps), ``residual_id``;
        ``theta``, ``theta_prev`` (deg: turning angles and the tracker's predictor of each,
        the previous turning angle, signed by the body bend where the table has it),
        ``turn_id``;
        ``n_segments``, ``n_turn_outliers``. ``*_id`` arrays give the fish of each sample.
    """
    seg = confident_segments(tracks, min_len=min_len)
    steps, step_id, res, res_id, th, th_prev, turn_id = ([] for _ in range(7))
    n_out = 0
    for _, g in seg.groupby("segment", sort=True):
        fish = g["id"].iloc[0]
        xy = g[["x", "y"]].to_numpy(float)
        L = np.hypot(*np.diff(xy, axis=0).T)  # L[k]: step into frame k + 1
        steps.append(L)
        step_id.append(np.full(L.size, fish))
        if L.size >= 4:
            # history of L[k]: L[k-1] (newest), L[k-2], L[k-3]
            hist = np.stack([L[2:-1], L[1:-2], L[:-3]], axis=-1)
            res.append(L[3:] - predict_step_length(hist))
            res_id.append(np.full(L.size - 3, fish))
        theta = wrap180(np.diff(g["angle"].to_numpy(float)))
        if theta.size >= 2:
            t, tp = theta[1:], theta[:-1]
            if "bend" in g:
                # the tracker's predictor of theta_t: |theta_{t-1}| to the side the body
                # is bent to at t-1 (0 if straight); the last change where not measured
                bend = g["bend"].to_numpy(float)[1:-1]
                side = np.where(np.abs(bend) >= BEND_MIN, np.sign(bend), 0.0)
                tp = np.where(np.isnan(bend), tp, side * np.abs(tp))
            good = (np.abs(t) <= max_turn_deg) & (np.abs(tp) <= max_turn_deg)
            n_out += int((~good).sum())
            th.append(t[good])
            th_prev.append(tp[good])
            turn_id.append(np.full(int(good.sum()), fish))

    def cat(parts, dtype=float):
        return np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)

    return {
        "step": cat(steps),
        "step_id": cat(step_id, seg["id"].dtype if len(seg) else np.int64),
        "residual": cat(res),
        "residual_id": cat(res_id, seg["id"].dtype if len(seg) else np.int64),
        "theta": cat(th),
        "theta_prev": cat(th_prev),
        "turn_id": cat(turn_id, seg["id"].dtype if len(seg) else np.int64),
        "n_segments": int(seg["segment"].nunique()) if len(seg) else 0,
        "n_turn_outliers": n_out,
    }


# ----------------------------------------------------------------------------- fits


def fit_double_gaussian(
    x: np.ndarray, max_iter: int = 500, tol: float = 1e-9
) -> tuple[float, float, float]:
    """Maximum-likelihood mixture of two zero-mean Gaussians, by EM.

    ``p(x) = w N(x; 0, s1^2) + (1 - w) N(x; 0, s2^2)`` with ``s1 <= s2``.

    Parameters
    ----------
    x : ndarray, shape (n,)
        Samples (any unit; the sigmas come out in it).
    max_iter : int
        EM iterations at most.
    tol : float
        Stop when the mean log-likelihood improves by less than this.

    Returns
    -------
    w, s1, s2 : float
        Weight of the narrow component and the two standard deviations (``s1 <= s2``),
        each sigma at least ``MIN_SIGMA_DEG``.
    """
    x = np.asarray(x, dtype=np.float64)
    x2 = x * x
    sd = max(float(np.sqrt(x2.mean())), MIN_SIGMA_DEG)
    w, s1, s2 = 0.5, 0.5 * sd, 2.0 * sd
    prev = -np.inf
    for _ in range(max_iter):
        l1 = np.log(w) - np.log(s1) - 0.5 * x2 / s1**2
        l2 = np.log1p(-w) - np.log(s2) - 0.5 * x2 / s2**2
        top = np.maximum(l1, l2)
        tot = top + np.log(np.exp(l1 - top) + np.exp(l2 - top))
        ll = float(tot.mean()) - 0.5 * np.log(2 * np.pi)
        r = np.exp(l1 - tot)
        w = float(np.clip(r.mean(), 1e-6, 1 - 1e-6))
        s1 = max(float(np.sqrt((r * x2).sum() / max(r.sum(), 1e-12))), MIN_SIGMA_DEG)
        s2 = max(float(np.sqrt(((1 - r) * x2).sum() / max((1 - r).sum(), 1e-12))), MIN_SIGMA_DEG)
        if ll - prev < tol:
            break
        prev = ll
    if s1 > s2:
        w, s1, s2 = 1.0 - w, s2, s1
    return w, s1, s2


def _fit(samples: dict, mask_res=None, mask_turn=None) -> dict:
    res = samples["residual"] if mask_res is None else samples["residual"][mask_res]
    th = samples["theta"] if mask_turn is None else samples["theta"][mask_turn]
    tp = samples["theta_prev"] if mask_turn is None else samples["theta_prev"][mask_turn]
    denom = float((tp * tp).sum())
    d_raw = float((th * tp).sum() / denom) if denom > 0 else 0.0
    d = float(np.clip(d_raw, 0.0, 1.0))
    w, s1, s2 = fit_double_gaussian(wrap180(th - d * tp))
    return {
        "sigma_v_px": float(res.std()),
        "sigma_theta1_deg": s1,
        "sigma_theta2_deg": s2,
        "theta_mix": w,
        "turn_decay": d,
        "turn_decay_unclipped": d_raw,
        "step_residual_mean_px": float(res.mean()),
        "turn_mean_deg": float(th.mean()) if th.size else 0.0,
        "n_steps": int(res.size),
        "n_turns": int(th.size),
    }


def _r(v, nd=4):
    return round(float(v), nd)


def fit_motion(
    tracks: pd.DataFrame,
    fps: float | None = None,
    min_len: int = 10,
    min_steps: int = MIN_STEPS,
    per_fish_min_steps: int = PER_FISH_MIN_STEPS,
    max_turn_deg: float = MAX_TURN_DEG,
) -> dict:
    """Estimate the tracker's motion parameters from confidently tracked segments.

    Parameters
    ----------
    tracks : pandas.DataFrame
        2D track table (``frame, id, x, y, angle, n_in_blob, coasting``; px, deg).
    fps : float, optional
        Frame rate, frames/s; adds the mean step in px/s.
    min_len : int
        Shortest confident segment used, frames.
    min_steps : int
        Step residuals and turn pairs needed for the pooled fit.
    per_fish_min_steps : int
        Step residuals (and turn pairs) a fish needs for its own entry in ``per_fish``.
    max_turn_deg : float
        Turns beyond this (deg) are taken for head / tail flips and left out.

    Returns
    -------
    dict
        The five ``track2d`` keys ``sigma_v_px`` (px/frame), ``sigma_theta1_deg``,
        ``sigma_theta2_deg`` (deg), ``theta_mix`` (weight of the narrow Gaussian),
        ``turn_decay`` (d of eq. 6, in [0, 1]); and diagnostics: ``turn_decay_unclipped``,
        ``step_mean_px`` (mean step, px/frame), ``step_residual_mean_px``,
        ``turn_mean_deg`` (mean turning angle; the model assumes 0),
        ``step_mean_px_per_s`` and ``fps`` (when ``fps`` is given), ``n_segments``,
        ``n_steps`` (step residuals), ``n_turns`` (turn pairs), ``n_turn_outliers``,
        ``min_len``, ``max_turn_deg``, and ``per_fish``: fish id -> the same five keys with
        ``step_mean_px``, ``n_steps``, ``n_turns``, for fish with enough data. Use
        :func:`motion_params` to keep the tracker keys only.

    Raises
    ------
    Zf3dError
        Fewer than ``min_steps`` confident step residuals or turn pairs.
    """
    s = motion_samples(tracks, min_len=min_len, max_turn_deg=max_turn_deg)
    n_res, n_turn = s["residual"].size, s["theta"].size
    if min(n_res, n_turn) < min_steps:
        raise Zf3dError(
            f"fit-motion: too few confident steps: found {n_res} step residuals and {n_turn} "
            f"turn pairs in {s['n_segments']} segments (isolated, not coasting, >= {min_len} "
            f"frames), need at least {min_steps}; track a longer video or lower --min-len"
        )
    fit = _fit(s)
    out = {k: _r(fit[k]) for k in MOTION_KEYS}
    out["turn_decay_unclipped"] = _r(fit["turn_decay_unclipped"])
    out["step_mean_px"] = _r(s["step"].mean())
    out["step_residual_mean_px"] = _r(fit["step_residual_mean_px"])
    out["turn_mean_deg"] = _r(fit["turn_mean_deg"])
    if fps:
        out["fps"] = float(fps)
        out["step_mean_px_per_s"] = _r(s["step"].mean() * float(fps))
    out.update(
        n_segments=s["n_segments"],
        n_steps=int(n_res),
        n_turns=int(n_turn),
        n_turn_outliers=int(s["n_turn_outliers"]),
        min_len=int(min_len),
        max_turn_deg=float(max_turn_deg),
    )
    per_fish = {}
    for fish in np.unique(s["residual_id"]):
        mr, mt = s["residual_id"] == fish, s["turn_id"] == fish
        if min(mr.sum(), mt.sum()) < per_fish_min_steps:
            continue
        f = _fit(s, mr, mt)
        key = int(fish) if float(fish) == int(fish) else fish
        per_fish[key] = {k: _r(f[k]) for k in MOTION_KEYS}
        per_fish[key]["step_mean_px"] = _r(s["step"][s["step_id"] == fish].mean())
        per_fish[key]["n_steps"] = int(mr.sum())
        per_fish[key]["n_turns"] = int(mt.sum())
    out["per_fish"] = per_fish
    log.info(
        "motion fit on %d segments, %d steps, %d turns: sigma_v %.3f px, turning sigmas "
        "%.3f / %.3f deg (narrow weight %.3f), turn decay %.3f; mean step %.3f px/frame",
        out["n_segments"],
        n_res,
        n_turn,
        out["sigma_v_px"],
        out["sigma_theta1_deg"],
        out["sigma_theta2_deg"],
        out["theta_mix"],
        out["turn_decay"],
        out["step_mean_px"],
    )
    if s["n_turn_outliers"]:
        log.info(
            "%d turn pairs beyond +-%g deg left out (head / tail flips)",
            s["n_turn_outliers"],
            max_turn_deg,
        )
    return out


def motion_params(fit: dict) -> dict:
    """The ``track2d`` parameters of a :func:`fit_motion` result (the five motion keys)."""
    return {k: fit[k] for k in MOTION_KEYS}


# ----------------------------------------------------------------------------- files


def write_motion_yaml(fit: dict, path: str | Path, source: str | None = None) -> None:
    """Write a fit as a ``track2d`` parameter file, atomically.

    The five motion keys are the file's mapping (so it is a valid ``--params`` for
    ``zf3d track2d``); everything else (counts, mean step, ``per_fish``) follows as a
    commented YAML block under a ``fit:`` key, read back by :func:`read_motion_yaml`.
    """
    from zf3d.io.tables import atomic_path

    rest = {k: v for k, v in fit.items() if k not in MOTION_KEYS}
    if source:
        rest = {"source": str(source), **rest}
    head = "# track2d motion parameters fitted by zf3d fit-motion (paper section 4.1)\n"
    body = yaml.safe_dump(motion_params(fit), sort_keys=False)
    diag = yaml.safe_dump({"fit": rest}, sort_keys=False)
    text = head + body + FIT_MARKER + "\n" + "".join(f"# {ln}\n" for ln in diag.splitlines())
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)


def read_motion_yaml(path: str | Path) -> tuple[dict, dict]:
    """Read a file of :func:`write_motion_yaml`: ``(track2d params, fit diagnostics)``."""
    text = Path(path).read_text()
    params = yaml.safe_load(text) or {}
    diag = {}
    if FIT_MARKER in text:
        tail = text.split(FIT_MARKER, 1)[1].splitlines()
        lines = [ln[2:] if ln.startswith("# ") else ln.lstrip("#") for ln in tail]
        diag = (yaml.safe_load("\n".join(lines)) or {}).get("fit", {})
    return params, diag


# ----------------------------------------------------------------------------- figure


def _bins(x: np.ndarray, width: float, max_bins: int = 200) -> np.ndarray:
    lo, hi = np.percentile(x, [0.5, 99.5]) if x.size else (-1.0, 1.0)
    lo, hi = min(lo, -width), max(hi, width)
    width = max(width, (hi - lo) / max_bins)
    return np.arange(np.floor(lo / width) - 0.5, np.ceil(hi / width) + 1.0) * width


def motion_figure(tracks: pd.DataFrame, fit: dict, path: str | Path) -> None:
    """Histograms of the motion samples with the fitted curves (paper section 4.1), PNG.

    Panels: step-length residual (1 px bins) with the fitted Gaussian; turning residual
    ``theta_t - d theta_{t-1}`` (1 deg bins) with the fitted double Gaussian and its two
    components, the raw turning angles ``theta_t`` as a step outline; ``theta_t`` against
    ``theta_{t-1}`` with the fitted slope ``d``.

    Parameters
    ----------
    tracks : pandas.DataFrame
        The track table the fit was made on.
    fit : dict
        Result of :func:`fit_motion` (its ``min_len`` / ``max_turn_deg`` are reused).
    path : str or Path
        PNG to write (atomically).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from zf3d.io.tables import atomic_path

    s = motion_samples(
        tracks,
        min_len=int(fit.get("min_len", 10)),
        max_turn_deg=float(fit.get("max_turn_deg", MAX_TURN_DEG)),
    )
    d = float(fit["turn_decay"])
    res = s["residual"]
    turn_res = wrap180(s["theta"] - d * s["theta_prev"])
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))

    ax = axes[0]
    sv = float(fit["sigma_v_px"])
    b = _bins(res, min(1.0, sv / 3.0))
    ax.hist(res, bins=b, color="0.7", label=f"residual (n={res.size})")
    xs = np.linspace(b[0], b[-1], 400)
    mu = float(fit.get("step_residual_mean_px", res.mean()))
    dens = np.exp(-0.5 * ((xs - mu) / sv) ** 2) / (sv * np.sqrt(2 * np.pi))
    ax.plot(xs, dens * res.size * (b[1] - b[0]), "C3", label=f"N({mu:.2f}, {sv:.3f}$^2$)")
    ax.set_xlabel("step length - third-order prediction (px/frame)")
    ax.set_ylabel("count")
    ax.set_title("step length (eq. 4-5)")
    ax.legend(fontsize=8)

    ax = axes[1]
    b = _bins(turn_res, min(1.0, float(fit["sigma_theta1_deg"]) / 2.0))
    ax.hist(
        turn_res, bins=b, color="0.7", label=rf"$\theta_t - d\,\theta_{{t-1}}$ (n={turn_res.size})"
    )
    ax.hist(s["theta"], bins=b, histtype="step", color="0.3", label=r"$\theta_t$")
    xs = np.linspace(b[0], b[-1], 600)
    w, s1, s2 = (float(fit[k]) for k in ("theta_mix", "sigma_theta1_deg", "sigma_theta2_deg"))
    scale = turn_res.size * (b[1] - b[0])
    g1 = w * np.exp(-0.5 * (xs / s1) ** 2) / (s1 * np.sqrt(2 * np.pi)) * scale
    g2 = (1 - w) * np.exp(-0.5 * (xs / s2) ** 2) / (s2 * np.sqrt(2 * np.pi)) * scale
    ax.plot(xs, g1 + g2, "C3", label="double Gaussian")
    ax.plot(xs, g1, "C0--", lw=1, label=rf"$\sigma_1$={s1:.3f}, w={w:.2f}")
    ax.plot(xs, g2, "C2--", lw=1, label=rf"$\sigma_2$={s2:.3f}")
    ax.set_xlabel("turning angle (deg/frame)")
    ax.set_ylabel("count")
    ax.set_title("turning (eq. 6-7)")
    ax.legend(fontsize=8)

    ax = axes[2]
    ax.plot(s["theta_prev"], s["theta"], ".", ms=2, alpha=0.3, color="0.4")
    lim = float(np.percentile(np.abs(s["theta_prev"]), 99.5)) if s["theta"].size else 1.0
    xs = np.array([-lim, lim])
    ax.plot(xs, d * xs, "C3", label=f"d = {d:.3f}")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel(r"$\theta_{t-1}$, to the side of the bend where measured (deg)")
    ax.set_ylabel(r"$\theta_t$ (deg)")
    ax.set_title("turn attenuation (eq. 6)")
    ax.legend(fontsize=8)

    fig.suptitle(
        f"motion fit: {fit.get('n_segments', '?')} segments, {res.size} steps, "
        f"{s['theta'].size} turns"
    )
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)

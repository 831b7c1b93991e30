"""Overlay videos: the 2D tracks drawn on the recording, for checking identities by eye.

:func:`draw_frame` is pure: one frame and the track rows of that frame (and of the frames
before it, for the trail) in, a BGR image out. :func:`write_overlay` streams a
:class:`~zf3d.io.video.FrameSource` through it into an mp4 file, written atomically, and
saves a PNG still of the middle frame next to it.

Drawing conventions: per fish its ellipse (``major``/``minor`` full axis lengths, px;
``angle`` the head direction, deg, image frame with y down, as ``cv2.ellipse`` takes it), a
short tick out of the head end, a dot on the tracked point, its id (with a ``+`` when it
shares its blob with other fish, ``n_in_blob`` > 1), and a trail of its last positions
fading with age. Id ``k`` always has the colour :func:`id_colour` gives it (a
golden-ratio hue sequence, so neighbouring ids get far-apart hues). Coasting fish (no
observation) are drawn thinner and dashed.
"""

from __future__ import annotations

import colorsys
import itertools
import logging
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from zf3d.errors import Zf3dError
from zf3d.io.tables import TRACKS2D_COLUMNS, atomic_path

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = list(TRACKS2D_COLUMNS)  # frame, id, x, y, major, minor, angle

_GOLDEN = 0.618033988749895
_SHIFT = 4  # sub-pixel bits for the cv2 drawing calls (coordinates * 16)
_ONE = 1 << _SHIFT
_LIMIT = 1e5  # px; keeps wild coordinates inside cv2's int range
_AA = cv2.LINE_AA
_FONT = cv2.FONT_HERSHEY_SIMPLEX
ARENA_COLOUR = (160, 160, 160)  # BGR: the arena outline, apart from every id's colour


def id_colour(fid: int) -> tuple[int, int, int]:
    """The fixed BGR colour of fish id ``fid``.

    Parameters
    ----------
    fid : int
        Fish id; negative ids (unlinked detections) are grey.

    Returns
    -------
    tuple of int
        ``(b, g, r)``, each 0..255.
    """
    fid = int(fid)
    if fid < 0:
        return (160, 160, 160)
    # Ids k and k + 5 (and k + 13...) get close hues; odd ids are darker to tell them apart.
    sat, val = (1.0, 0.8) if fid % 2 else (0.85, 1.0)
    r, g, b = colorsys.hsv_to_rgb((fid * _GOLDEN) % 1.0, sat, val)
    return (round(255 * b), round(255 * g), round(255 * r))


def _pt(x: float, y: float) -> tuple[int, int]:
    """A point in cv2's fixed-point format (``_SHIFT`` fractional bits)."""
    return (
        int(round(np.clip(x, -_LIMIT, _LIMIT) * _ONE)),
        int(round(np.clip(y, -_LIMIT, _LIMIT) * _ONE)),
    )


def _check_rows(rows: pd.DataFrame, what: str) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in rows.columns]
    if missing:
        raise Zf3dError(
            f"{what}: missing column(s) {', '.join(missing)}; expected at least "
            f"{','.join(REQUIRED_COLUMNS)} (have {','.join(map(str, rows.columns))})"
        )


def _coasting(rows: pd.DataFrame) -> np.ndarray:
    if "coasting" not in rows.columns:
        return np.zeros(len(rows), bool)
    c = rows["coasting"]
    if c.dtype == object:  # "True"/"False" strings from a hand-made CSV
        c = c.astype(str).str.lower().isin(["true", "1"])
    return c.fillna(False).to_numpy(bool)


def _dashed_ellipse(img, centre, axes, angle, colour, thickness) -> None:
    # cv2 has no dashed style: sample the outline finely and draw every other piece of a
    # fixed arc length (dashes of equal length on long and short axes alike).
    t = np.linspace(0.0, 2.0 * np.pi, 181)
    c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
    ex, ey = axes[0] * np.cos(t), axes[1] * np.sin(t)
    px, py = centre[0] + c * ex - s * ey, centre[1] + s * ex + c * ey
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(px), np.diff(py)))])
    dash = 2.0 * thickness + 3.0  # px: dash and gap
    on = (arc // dash) % 2 == 0
    for i in range(len(t) - 1):
        if on[i] and on[i + 1]:
            p0, p1 = _pt(px[i], py[i]), _pt(px[i + 1], py[i + 1])
            cv2.line(img, p0, p1, colour, thickness, _AA, _SHIFT)


def _text(img, text, org, scale, colour, thickness) -> None:
    # Dark outline first, so the label reads on light and dark backgrounds.
    cv2.putText(img, text, org, _FONT, scale, (0, 0, 0), thickness + 2, _AA)
    cv2.putText(img, text, org, _FONT, scale, colour, thickness, _AA)


def _draw_trails(
    img: np.ndarray, trail_rows: pd.DataFrame, frame: int, trail: int, s: float, thickness: int
) -> None:
    """Alpha-blend the trails into ``img`` in place: one layer and one alpha mask, one blend."""
    t = trail_rows[(trail_rows["frame"] > frame - trail) & (trail_rows["frame"] <= frame)]
    t = t[np.isfinite(t["x"].to_numpy(float)) & np.isfinite(t["y"].to_numpy(float))]
    if len(t) < 2:
        return
    layer = img.copy()
    alpha = np.zeros(img.shape[:2], np.uint8)
    for fid, g in t.sort_values("frame").groupby("id", sort=False):
        colour = id_colour(fid)
        f = g["frame"].to_numpy(float)
        x, y = g["x"].to_numpy(float) * s, g["y"].to_numpy(float) * s
        for i in range(len(g) - 1):
            a = int(round(255 * (1.0 - (frame - f[i + 1]) / trail)))  # newest end: opaque
            p0, p1 = _pt(x[i], y[i]), _pt(x[i + 1], y[i + 1])
            cv2.line(layer, p0, p1, colour, thickness, _AA, _SHIFT)
            cv2.line(alpha, p0, p1, a, thickness, _AA, _SHIFT)
    on = alpha > 0
    a = alpha[on].astype(np.float32)[:, None] / 255.0
    img[on] = (img[on] * (1.0 - a) + layer[on] * a + 0.5).astype(np.uint8)


def draw_frame(
    image: np.ndarray,
    rows: pd.DataFrame,
    *,
    frame: int | None = None,
    trail_rows: pd.DataFrame | None = None,
    trail: int = 30,
    scale: float = 1.0,
    arena: np.ndarray | None = None,
) -> np.ndarray:
    """Draw the fish of one frame on a copy of ``image``.

    Per fish: ellipse, head tick, a dot on ``(x, y)``, the id (``+``: blob shared), the trail;
    coasting fish dashed and thinner. A header gives the frame and the number of ids drawn.

    Parameters
    ----------
    image : ndarray, shape (h, w) or (h, w, 3), uint8
        The video frame, grey or BGR. Not modified.
    rows : DataFrame
        The track rows of this frame: ``frame, id, x, y, major, minor, angle`` (px, px, px,
        px, deg), optionally ``n_in_blob`` and ``coasting`` (bool). Rows with a non-finite
        ``x`` or ``y`` are skipped.
    frame : int, optional
        Frame number for the header (default: the rows' ``frame``; omitted when unknown).
    trail_rows : DataFrame, optional
        Rows of this and earlier frames (``frame, id, x, y``); those in ``(frame - trail,
        frame]`` are drawn as a trail per id, fading with age. Needs ``frame``.
    trail : int
        Trail length, frames (0: no trail).
    scale : float
        Output size / input size; the image is resized first and the fish drawn at
        ``scale`` times their coordinates, so lines and text stay sharp.
    arena : ndarray, shape (k, 2), optional
        The arena outline tracked inside (px), drawn as a thin grey line.

    Returns
    -------
    ndarray, shape (round(h * scale), round(w * scale), 3), uint8
        The BGR frame with the overlay.

    Raises
    ------
    Zf3dError
        An image that is not 2D grey or 3-channel uint8, missing columns, a bad ``scale``.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or not (
        image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)
    ):
        raise Zf3dError(
            f"overlay: frame of shape {image.shape} and dtype {image.dtype}; expected a "
            "(h, w) or (h, w, 3) uint8 image"
        )
    if not (np.isfinite(scale) and scale > 0):
        raise Zf3dError(f"overlay: scale {scale!r}; expected a positive number, e.g. 0.5")
    _check_rows(rows, "overlay rows")
    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    h, w = img.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    if size != (w, h):
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    s = float(scale)
    # Line width and font grow with the output so the overlay reads at any resolution.
    thick = max(1, round(min(size) / 500))
    font = max(0.35, min(size) / 1500)
    if frame is None and len(rows):
        frame = int(rows["frame"].iloc[0])

    if arena is not None:
        outline = np.rint(np.asarray(arena, dtype=np.float64) * s * _ONE).astype(np.int32)
        cv2.polylines(img, [outline], True, ARENA_COLOUR, max(1, thick - 1), _AA, _SHIFT)
    if trail_rows is not None and trail > 0 and frame is not None:
        _draw_trails(img, trail_rows, int(frame), int(trail), s, thick)

    ok = np.isfinite(rows["x"].to_numpy(float)) & np.isfinite(rows["y"].to_numpy(float))
    shown = rows[ok]
    coast = _coasting(rows)[ok]
    for (_, r), c in zip(shown.iterrows(), coast, strict=True):
        fid = int(r["id"])
        colour = id_colour(fid)
        x, y = float(r["x"]) * s, float(r["y"]) * s
        major, minor, ang = (float(r[k]) for k in ("major", "minor", "angle"))
        a_half = 0.5 * major * s if np.isfinite(major) and major > 0 else 6.0 * s
        b_half = 0.5 * minor * s if np.isfinite(minor) and minor > 0 else a_half
        lw = max(1, thick - 1) if c else thick
        if np.isfinite(ang):
            if c:
                _dashed_ellipse(img, (x, y), (a_half, b_half), ang, colour, lw)
            else:
                cv2.ellipse(
                    img, _pt(x, y), _pt(a_half, b_half), ang, 0, 360, colour, lw, _AA, _SHIFT
                )
            u = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
            tip = np.array([x, y]) + a_half * u
            tick = tip + max(4.0, 0.35 * a_half) * u
            cv2.line(img, _pt(*tip), _pt(*tick), colour, lw + 1, _AA, _SHIFT)
        else:  # no orientation: a circle
            cv2.circle(img, _pt(x, y), int(a_half * _ONE), colour, lw, _AA, _SHIFT)
        cv2.circle(img, _pt(x, y), int(max(1.5, 1.5 * thick) * _ONE), colour, -1, _AA, _SHIFT)
        label = str(fid) + ("+" if "n_in_blob" in r and r["n_in_blob"] > 1 else "")
        org = (int(round(x + 0.7 * a_half + 3)), int(round(y - 0.7 * a_half - 3)))
        _text(img, label, org, font, colour, thick)

    # Header: frame number and how many ids are drawn (and of them, how many coast).
    head = f"frame {frame}" if frame is not None else "frame ?"
    head += f"  ids {shown['id'].nunique()}"
    if coast.any():
        head += f"  ({int(coast.sum())} coasting)"
    (tw, th), base = cv2.getTextSize(head, _FONT, font, thick)
    cv2.rectangle(img, (0, 0), (tw + 10, th + base + 10), (0, 0, 0), -1)
    cv2.putText(img, head, (5, th + 5), _FONT, font, (255, 255, 255), thick, _AA)
    return img


def write_overlay(
    source,
    tracks: pd.DataFrame,
    out: str | Path,
    *,
    trail: int = 30,
    start: int = 0,
    frames: int | None = None,
    scale: float = 1.0,
    fps: float | None = None,
    name: str = "tracks",
    arena: np.ndarray | None = None,
) -> dict:
    """Write the overlay video of ``tracks`` on ``source``, and a PNG still of its middle frame.

    Parameters
    ----------
    source : zf3d.io.video.FrameSource
        The view's frames (streamed; frames before ``start`` are decoded and skipped).
    tracks : DataFrame
        2D track table of this view: ``frame, id, x, y, major, minor, angle`` (px, deg),
        optionally ``n_in_blob`` and ``coasting``; 0-based frames.
    out : str or Path
        Output video, ``.mp4`` (mp4v codec). Written to a temporary file in the same folder
        and renamed at the end, as is the still ``out`` with suffix ``.png``: an error leaves
        neither behind.
    trail : int
        Trail length, frames (>= 0).
    start : int
        First frame drawn, 0-based.
    frames : int, optional
        Number of frames drawn (default: to the end of the video).
    scale : float
        Output size / video size (> 0).
    fps : float, optional
        Frame rate of the output, 1/s (default: the source's, else 30).
    name : str
        How to call the table in messages (its file name).
    arena : ndarray, shape (k, 2), optional
        The arena outline (px), drawn on every frame.

    Returns
    -------
    dict
        ``video``, ``still`` (Paths), ``frames`` (frames written), ``ids`` (distinct ids in
        the drawn range), ``size`` (``(width, height)`` of the output, px), ``still_frame``.

    Raises
    ------
    Zf3dError
        Missing columns, a table whose frames do not fit the video, an empty frame range,
        bad ``trail`` / ``scale`` / ``start`` / ``frames``, an output that is not ``.mp4`` or
        is the input video, a writer that cannot be opened.
    """
    out = Path(out)
    still = out.with_suffix(".png")
    n_src = len(source)
    _check_rows(tracks, name)
    if out.suffix.lower() != ".mp4":
        raise Zf3dError(f"{out}: the overlay is written as mp4; give an output ending in .mp4")
    if out.resolve() == Path(source.path).resolve():
        raise Zf3dError(f"{out}: this is the input video; give another output file")
    if int(trail) != trail or trail < 0:
        raise Zf3dError(f"overlay: --trail {trail!r}; expected an integer >= 0 (frames)")
    if not (np.isfinite(scale) and scale > 0):
        raise Zf3dError(f"overlay: --scale {scale!r}; expected a positive number, e.g. 0.5")
    if int(start) != start or start < 0:
        raise Zf3dError(f"overlay: --start {start!r}; expected a frame index >= 0")
    if frames is not None and (int(frames) != frames or frames < 1):
        raise Zf3dError(f"overlay: --frames {frames!r}; expected an integer >= 1")
    start, trail = int(start), int(trail)
    stop = n_src if frames is None else min(n_src, start + int(frames))
    if start >= n_src:
        raise Zf3dError(
            f"{source.path}: --start {start} is past the end of the video ({n_src} frames, "
            f"0..{n_src - 1}); give a smaller --start"
        )
    num = {}
    for col in REQUIRED_COLUMNS:
        v = pd.to_numeric(tracks[col], errors="coerce")
        integer = col in ("frame", "id")
        bad = (v.isna() | (v != v.round())) if integer else (v.isna() & tracks[col].notna())
        if bad.any():
            raise Zf3dError(
                f"{name}: {col} {tracks[col][bad].tolist()[0]!r} is not "
                f"{'an integer' if integer else 'a number'}; fix the table"
            )
        num[col] = v.astype(np.int64) if integer else v.astype(float)
    tracks = tracks.assign(**num).sort_values(["frame", "id"], kind="stable")
    if len(tracks) and int(tracks["frame"].max()) >= n_src:
        raise Zf3dError(
            f"{name}: frames up to {int(tracks['frame'].max())} but {source.path} has {n_src} "
            "frames; is this the track table of this view's video?"
        )
    f_all = tracks["frame"].to_numpy()
    lo, hi = np.searchsorted(f_all, [start, stop])
    if lo == hi:
        raise Zf3dError(
            f"{name}: no track rows in frames {start}..{stop - 1} (the table has frames "
            f"{f_all.min() if len(f_all) else '-'}..{f_all.max() if len(f_all) else '-'}); "
            "change --start / --frames"
        )
    n_ids = int(tracks["id"].iloc[lo:hi].nunique())
    fps = float(fps) if fps else (source.fps or 30.0)
    w, h = source.size
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    mid = start + (stop - 1 - start) // 2

    written, still_img, still_frame = 0, None, None
    with atomic_path(out) as tmp_v, atomic_path(still) as tmp_p:
        writer = cv2.VideoWriter(str(tmp_v), cv2.VideoWriter_fourcc(*"mp4v"), fps, size, True)
        if not writer.isOpened():
            raise Zf3dError(
                f"{out}: OpenCV cannot open an mp4v video writer here; check the folder is "
                "writable and OpenCV has its FFmpeg backend"
            )
        try:
            bar = tqdm(total=stop - start, desc="overlay", unit="frame", disable=None)
            for f, img in enumerate(itertools.islice(source, start, stop), start):
                a, b = np.searchsorted(f_all, [f, f + 1])
                t0 = np.searchsorted(f_all, f - trail + 1) if trail else a
                drawn = draw_frame(
                    img,
                    tracks.iloc[a:b],
                    frame=f,
                    trail_rows=tracks.iloc[t0:b],
                    trail=trail,
                    scale=scale,
                    arena=arena,
                )
                writer.write(drawn)
                written += 1
                bar.update()
                if f == mid or still_img is None:  # fallback: first frame, if mid is never read
                    still_img, still_frame = drawn, f
            bar.close()
        finally:
            writer.release()
        if written == 0:
            raise Zf3dError(f"{source.path}: no frame decoded in {start}..{stop - 1}")
        if written < stop - start:
            log.warning(
                "%s: only %d of %d frames decoded (the container's frame count is too high)",
                source.path,
                written,
                stop - start,
            )
        if not cv2.imwrite(str(tmp_p), still_img):
            raise Zf3dError(f"{still}: could not write the PNG still")
    log.info(
        "wrote %s: %d frames (%d..%d), %dx%d px, %.2f fps, %d distinct ids; still (frame %d) %s",
        out,
        written,
        start,
        start + written - 1,
        size[0],
        size[1],
        fps,
        n_ids,
        still_frame,
        still,
    )
    return {
        "video": out,
        "still": still,
        "frames": written,
        "ids": n_ids,
        "size": size,
        "still_frame": still_frame,
    }

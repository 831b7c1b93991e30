"""The ``zf3d`` command line: one subcommand per pipeline stage, plus ``run`` for all.

All file I/O of the stages happens here (and in :mod:`zf3d.io`); the stage modules are
pure. Errors of the user's input end in one line on stderr and exit status 2, and no
partial output files (every file is written atomically).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import yaml

from zf3d import __version__
from zf3d.errors import Zf3dError

log = logging.getLogger("zf3d")


# -- helpers --------------------------------------------------------------------------------
def _setup_logging(logfile: str | None, verbose: bool = False) -> None:
    root = logging.getLogger()
    root.handlers.clear()
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    fmt = logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S")
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(fmt)
    root.addHandler(console)
    if logfile:
        Path(logfile).parent.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(logfile, mode="w")
        fh.setFormatter(fmt)
        root.addHandler(fh)
    for noisy in ("matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


def _params(text: str | None, section: str | None = None, flag: str = "--params") -> dict:
    """``--params``: inline JSON, or a path to a YAML / JSON file; checked against the
    workflow schema's ``section`` (config/schema.yaml) when given."""
    if not text:
        return {}
    if os.path.isfile(text):
        data = yaml.safe_load(Path(text).read_text())
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise Zf3dError(f"{flag}: not JSON and not a file: {text[:60]!r} ({exc})") from exc
    if not isinstance(data, dict):
        raise Zf3dError(f"{flag}: expected a mapping, got {type(data).__name__}")
    if section is not None:
        from zf3d.workflow import check_section

        check_section(data, section, flag)
    return data


def _fps(exp, sources) -> float:
    if exp.fps:
        return exp.fps
    for src in sources:
        if src.fps:
            return src.fps
    raise Zf3dError(
        f"{exp.root / 'experiment.yaml'}: no frame rate; add 'fps: 30' (the videos do not say)"
    )


# -- subcommands ----------------------------------------------------------------------------
def cmd_check(a) -> None:
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import atomic_path
    from zf3d.io.video import view_sources
    from zf3d.workflow import check_calibration, fuse3d_method

    exp = load_experiment(a.experiment)
    check_calibration(exp)
    # the 3D method fuse3d will run (auto: track3d where every view has a video)
    method3d = fuse3d_method(exp, a.fuse3d_method) if exp.stereo else None
    sources = view_sources(exp)
    views = {}
    for v in exp.views:
        if v not in sources:
            views[v] = {"detections": str(exp.detections(v))}
            continue
        src = sources[v]
        src.check_end()
        views[v] = {"video": str(src.path), "frames": src.n_frames, "first_frame": src.offset,
                    "fps": src.fps, "size_px": list(src.size)}  # fmt: skip
        arena = _arena(exp, v, src)  # a bad polygon, or no round wall for "auto": an error
        if arena is not None:
            lo, hi = arena.min(axis=0), arena.max(axis=0)
            views[v]["arena"] = {
                "from": "auto" if exp.arena(v) == "auto" else "polygon",
                "points": len(arena),
                "bounds_px": [round(float(c), 1) for c in (*lo, *hi)],
            }
    given = (exp.root / "calibration.yaml").is_file()
    summary = {
        "experiment": str(exp.root),
        "fish": exp.fish,
        "stereo": exp.stereo,
        "views": views,
        "calibration": "given" if given else "boards" if exp.has_calibration_images else "none",
        **({"fuse3d_method": method3d} if method3d else {}),
    }
    log.info(
        "%s: %d fish, views %s%s: looks fine",
        exp.root,
        exp.fish,
        ", ".join(exp.views),
        f", 3D method {method3d}" if method3d else "",
    )
    if a.out:
        with atomic_path(a.out) as tmp:
            tmp.write_text(yaml.safe_dump(summary, sort_keys=False))


def cmd_synth(a) -> None:
    from zf3d.synth import make_experiment

    out = make_experiment(
        a.out,
        fish=a.fish,
        frames=a.frames,
        mono=a.mono,
        seed=a.seed,
        image_size=(a.width, a.height),
        fps=a.fps,
    )
    log.info("synthetic experiment written to %s", out)


def cmd_calibrate(a) -> None:
    from zf3d import calibrate
    from zf3d.io.calibration import write_calibration
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import atomic_path, write_table

    exp = load_experiment(a.experiment)
    out = Path(a.out)
    given = exp.root / "calibration.yaml"
    result = None
    if given.is_file():
        group = _read_any_calibration(given).subset(exp.views)
        extra = {"source": str(given)}
        log.info("calibration taken from %s", given)
    else:
        result = calibrate.calibrate(exp, _params(a.params, "calibrate"))
        group, extra = result.group, result.extra
        for name, info in extra.get("cameras", {}).items():
            log.info(
                "camera %s: RMS %.3f px over %s images", name, info["rms_px"], info["n_images"]
            )
        if "stereo" in extra:
            log.info("stereo RMS %.3f px", extra["stereo"]["rms_px"])
        # World frame from experiment.yaml (before the interfaces, which are given in it).
        from zf3d.world import apply_world

        group, info = apply_world(
            group,
            exp.config.get("world"),
            exp.root / "calib",
            exp.board(),
            str(exp.root / "experiment.yaml"),
        )
        if info:
            group.metadata = {**group.metadata, "world": info}  # kept by read_calibration
            result.group = group
            log.info(
                "world frame %s: mean residuals %s px", info["frame"], info["mean_residual_px"]
            )
    group = group.with_interfaces(
        exp.config.get("interfaces") or {}, str(exp.root / "experiment.yaml")
    )
    if a.compare:
        table = calibrate.compare(group, _read_any_calibration(Path(a.compare)))
        log.info("difference to %s:\n%s", a.compare, table.round(3).to_string(index=False))
        write_table(table, out / "calibration_compare.csv")
    if result is not None:
        with atomic_path(out / "calibration_qc.png") as tmp:
            calibrate.qc_figure(result, tmp)
    else:
        _placeholder_qc(out / "calibration_qc.png", f"calibration taken from {given}")
    write_calibration(group, out / "calibration.yaml", extra=extra)
    log.info("wrote %s", out / "calibration.yaml")


ARENA_SAMPLE_FRAMES = 30  # frames whose median shows the wall for arena "auto"


def _arena(exp, view: str, src):
    """The arena polygon of ``view`` (shape (k, 2), px) or None: experiment.yaml's polygon,
    or for ``"auto"`` the round wall found in the median of a sample of ``src``'s frames;
    checked against the video's image. Errors name experiment.yaml."""
    import numpy as np

    from zf3d.detect import arena_polygon, estimate_background

    arena = exp.arena(view)
    if arena is None:
        return None
    where = f"{exp.root / 'experiment.yaml'}: arena {view}"
    if arena == "auto":
        poly = arena_polygon(estimate_background(src.sample(ARENA_SAMPLE_FRAMES)), where)
    else:
        poly = np.asarray(arena, dtype=np.float64)
    try:
        src.masked(poly)
    except Zf3dError as err:
        raise Zf3dError(f"{where}: {err}") from err
    return poly


def _view_source(exp, view: str, src):
    """``src`` masked to the view's arena of experiment.yaml, if it has one."""
    arena = _arena(exp, view, src)
    if arena is None:
        return src
    log.info("%s: tracking inside the arena of experiment.yaml only", view)
    return src.masked(arena)


def _read_any_calibration(path: Path):
    """A calibration in any format zf3d reads: calibration.yaml, anipose .toml, 3D-ZeF folder."""
    if path.is_dir():
        from zf3d.io.zef import read_zef_calibration

        return read_zef_calibration(path)
    if path.suffix == ".toml":
        from zf3d.io.anipose import read_anipose_toml

        return read_anipose_toml(path)
    from zf3d.io.calibration import read_calibration

    return read_calibration(path)


def _placeholder_qc(path: Path, text: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from zf3d.io.tables import atomic_path

    fig, ax = plt.subplots(figsize=(5, 1.5))
    ax.axis("off")
    ax.text(0.5, 0.5, text, ha="center", va="center", wrap=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def cmd_track2d(a) -> None:
    from zf3d import track2d
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import TRACKS2D_COLUMNS, read_detections, read_table, write_table
    from zf3d.io.video import view_sources
    from zf3d.workflow import chunk_table

    exp = load_experiment(a.experiment)
    if a.view not in exp.views:
        raise Zf3dError(f"{exp.root / 'experiment.yaml'}: no view {a.view!r} (views: {exp.views})")
    path = exp.video(a.view)
    out = Path(a.out) / "tracks2d" / f"{a.view}.csv"
    if path is None:
        size = exp.image_size(a.view)
        det = read_detections(exp.detections(a.view), size)
        if len(exp.views) > 1:
            # Several views: the 3D linker gives the identities, on unlinked candidates.
            write_table(track2d.unlinked_detections(det), out)
            log.info("%s: %d external detections (unlinked, id -1) -> %s", a.view, len(det), out)
            return
        # One view: the particle filter links the detections (point likelihood).
        t0 = time.perf_counter()
        shape = None if size is None else (size[1], size[0])
        try:
            tracks = track2d.track_detections(
                det, exp.fish, _params(a.params, "track2d"), shape=shape
            )
        except Zf3dError as err:
            raise Zf3dError(f"{exp.detections(a.view)}: {err}") from err
        write_table(tracks, out)
        n_t = int(det["frame"].max()) + 1
        log.info(
            "%s: %d external detections, %d frames, %d fish, %.1f frames/s -> %s",
            a.view,
            len(det),
            n_t,
            exp.fish,
            n_t / (time.perf_counter() - t0),
            out,
        )
        return
    params = _params(a.params, "track2d")
    if a.join:  # chunks tracked as separate jobs: join them into the view's table
        tables = [read_table(c, TRACKS2D_COLUMNS) for c in a.join]
        write_table(track2d.join_chunk_tables(tables, params), out)
        log.info("%s: %d chunks joined and stitched -> %s", a.view, len(tables), out)
        return
    src = _view_source(exp, a.view, view_sources(exp)[a.view])
    t0 = time.perf_counter()
    if a.workers is not None:
        params["workers"] = a.workers
    if a.chunk is not None:
        out = chunk_table(a.out, a.view, a.chunk)
    try:
        if a.chunk is None:
            tracks = track2d.track_source(src, exp.fish, params)
        else:
            tracks = track2d.track_source_chunk(src, exp.fish, params, a.chunk)
    except Zf3dError as err:
        if str(err).startswith(str(path)):
            raise
        raise Zf3dError(f"{path}: {err}") from err
    dt = time.perf_counter() - t0
    write_table(tracks, out)
    n = tracks["frame"].nunique()
    log.info("%s: %d frames, %d fish, %.1f frames/s -> %s", a.view, n, exp.fish, n / dt, out)


def cmd_overlay(a) -> None:
    from zf3d import overlay
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import read_table
    from zf3d.io.video import view_sources

    exp = load_experiment(a.experiment)
    if a.view not in exp.views:
        raise Zf3dError(f"{exp.root / 'experiment.yaml'}: no view {a.view!r} (views: {exp.views})")
    path = exp.video(a.view)
    if path is None:
        raise Zf3dError(
            f"{exp.root / 'videos'}: view {a.view!r} has only detections "
            f"({exp.detections(a.view)}), no video to draw on; add videos/{a.view}.mp4"
        )
    tracks = read_table(a.tracks2d, overlay.REQUIRED_COLUMNS)
    src = view_sources(exp)[a.view]
    t0 = time.perf_counter()
    res = overlay.write_overlay(
        src,
        tracks,
        a.out,
        trail=a.trail,
        start=a.start,
        frames=a.frames,
        scale=a.scale,
        fps=exp.fps,
        name=str(a.tracks2d),
        arena=_arena(exp, a.view, src),
    )
    dt = time.perf_counter() - t0
    log.info(
        "%s: %d frames, %d ids, %.1f frames/s -> %s, %s",
        a.view,
        res["frames"],
        res["ids"],
        res["frames"] / dt,
        res["video"],
        res["still"],
    )


def cmd_fit_motion(a) -> None:
    from zf3d import motion
    from zf3d.io.tables import read_table

    tracks = read_table(a.tracks2d, motion.REQUIRED_COLUMNS)
    fit = motion.fit_motion(tracks, fps=a.fps, min_len=a.min_len)
    log.info("track2d motion parameters from %s: %s", a.tracks2d, motion.motion_params(fit))
    for fish, f in fit["per_fish"].items():
        log.info("  fish %s: %s", fish, {k: f[k] for k in motion.MOTION_KEYS})
    if a.out:
        motion.write_motion_yaml(fit, a.out, source=a.tracks2d)
        log.info("wrote %s (use it as: zf3d track2d ... --params %s)", a.out, a.out)
    else:
        print(yaml.safe_dump(motion.motion_params(fit), sort_keys=False), end="")
    if a.figure:
        motion.motion_figure(tracks, fit, a.figure)
        log.info("wrote %s", a.figure)


def cmd_fuse3d(a) -> None:
    from zf3d.fuse3d import fuse, with_defaults
    from zf3d.io.calibration import read_calibration
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import TRACKS2D_COLUMNS, atomic_path, read_table, write_table
    from zf3d.io.video import FrameSource
    from zf3d.workflow import fuse3d_method

    # the settings first: a typo fails before any data is read
    params = with_defaults(_params(a.params, "fuse3d"))
    detect_params = _params(a.detect_params, "track2d", "--detect-params")
    exp = load_experiment(a.experiment)
    out = Path(a.out)
    calib_path = Path(a.calibration) if a.calibration else out / "calibration.yaml"
    group = read_calibration(calib_path).subset(exp.views)
    tdir = Path(a.tracks2d) if a.tracks2d else out / "tracks2d"
    tracks = {v: read_table(tdir / f"{v}.csv", TRACKS2D_COLUMNS) for v in exp.views}
    fps = _fps(exp, [FrameSource(exp.video(v)) for v in exp.views if exp.video(v)])
    sources = None
    if fuse3d_method(exp, params["method"]) == "track3d":
        from zf3d.io.video import view_sources

        srcs = view_sources(exp)
        sources = [_view_source(exp, v, srcs[v]) for v in group.names]
    res = fuse(group, tracks, exp.fish, fps, params, sources, detect_params)
    write_table(res, out / "tracks3d.csv")
    meta = {
        "file": "tracks3d.csv",
        "frame": group.world,
        "frame_description": (
            f"origin at the optical centre of camera {group.names[0]!r}, OpenCV axes "
            "(x right, y down, z forward along its optical axis)"
            if group.world.startswith("camera:")
            else group.world
        ),
        "units": {
            "x,y,z": "mm",
            "vx,vy,vz": "mm/s",
            "sigma_mm": "mm",
            "cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz": "mm^2",
            "reproj_px": "px",
        },
        "columns": {
            "frame": "0-based frame index",
            "id": f"fish identity, 0..{exp.fish - 1}",
            "n_views": "views of the raw measurement (0 = bridged by the motion prior; "
            "method track3d: views where the fish's projected body lies on foreground)",
            "sigma_mm": "position standard deviation, sqrt(trace(cov) / 3)",
            "cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz": "covariance of the position: the "
            "smoother's marginal (the triangulation's with the smoother off); large along "
            "the ray where one view saw the fish",
            "reproj_px": "mean reprojection error of the raw triangulated point (NaN with "
            "method track3d, which triangulates nothing)",
        },
        "fps": fps,
        "fish": exp.fish,
        "views": exp.views,
        "method": res.attrs["method"],
        **({"smoother": res.attrs["smoother"]} if "smoother" in res.attrs else {}),
        # relative to the meta file: results stay byte-identical wherever they are written
        "calibration": os.path.relpath(calib_path, out),
    }
    with atomic_path(out / "tracks3d.meta.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(meta, sort_keys=False))
    log.info("wrote %s (%d rows)", out / "tracks3d.csv", len(res))


def cmd_export(a) -> None:
    from zf3d.export import summarize, trajectory_figure, write_exports
    from zf3d.io.experiment import load_experiment, load_yaml
    from zf3d.io.tables import (
        TRACKS2D_COLUMNS,
        TRACKS3D_COLUMNS,
        read_detections,
        read_table,
        write_table,
    )
    from zf3d.io.video import view_sources

    p = _params(a.params, "export")
    exp = load_experiment(a.experiment)
    out = Path(a.out)
    sources = list(view_sources(exp).values())
    fps = _fps(exp, sources)
    n_frames = max((s.n_frames for s in sources), default=0)
    from zf3d.workflow import Target

    kinds = Target(exp, str(out)).export_kinds()
    if not n_frames:  # detections only: the recording spans the frames of the detections
        n_frames = 1 + max(
            int(read_detections(exp.detections(v))["frame"].max()) for v in exp.views
        )
    what = a.what or "all"
    if what not in ("all", "summary", *kinds):
        raise Zf3dError(f"--what {what!r}: expected all, summary or one of {', '.join(kinds)}")

    # Analysis-ready exports (Parquet, kinematics, movement netCDF) of each track table.
    for kind in kinds if what == "all" else [k for k in kinds if k == what]:
        cols = {"tracks3d": TRACKS3D_COLUMNS, "tracksplane": ["frame", "id", "x", "y"]}.get(
            kind, TRACKS2D_COLUMNS
        )
        tracks = read_table(out / f"{kind}.csv", cols)
        meta_path = out / f"{kind}.meta.yaml"
        meta = load_yaml(meta_path) if meta_path.is_file() else {"views": [kind.split("/")[-1]]}
        files = write_exports(tracks, out, kind, fps, meta, n_frames=n_frames)
        log.info("%s: wrote %s", kind, ", ".join(f.name for f in files))
    if what not in ("all", "summary"):
        return

    # Per-experiment summary and figure, from the final tracks.
    if exp.stereo:
        tracks = read_table(out / "tracks3d.csv", TRACKS3D_COLUMNS)
        dims, unit = ["x", "y", "z"], "mm"
        summary = summarize(tracks, n_frames, fps, dims).assign(view="3d")
    else:
        parts = []
        for v in exp.views:
            t = read_table(out / "tracks2d" / f"{v}.csv", TRACKS2D_COLUMNS)
            parts.append(summarize(t, n_frames, fps, ["x", "y"]).assign(view=v))
        tracks = read_table(out / "tracks2d" / f"{exp.views[0]}.csv", TRACKS2D_COLUMNS)
        dims, unit = ["x", "y"], "px"
        summary = pd.concat(parts, ignore_index=True)
    write_table(summary, out / "summary.csv")
    trajectory_figure(
        tracks, out / "trajectories.png", dims, unit, dpi=int(p.get("figure_dpi", 110))
    )
    cov = summary["coverage"].mean() if len(summary) else 0.0
    log.info(
        "summary %s: %d fish expected, %d ids, %d frames, mean coverage %.1f %%",
        exp.name,
        exp.fish,
        summary["id"].nunique() if len(summary) else 0,
        n_frames,
        100 * cov,
    )


def _write_json(obj: dict, path: Path) -> None:
    from zf3d.io.tables import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2))


def cmd_evaluate(a) -> None:
    from zf3d.evaluate import crossing_partners, evaluate, format_table, position_columns
    from zf3d.io.tables import read_table

    res = read_table(a.result, ["frame", "id", "x", "y"])
    gt = read_table(a.gt, ["frame", "id", "x", "y"])
    if a.n_objects is not None and a.n_objects < 1:
        raise Zf3dError(f"--n-objects {a.n_objects}: must be a positive number of objects")
    if a.crossing_radius is not None and not a.crossing_radius > 0:
        raise Zf3dError(
            f"--crossing-radius {a.crossing_radius}: must be a positive distance (px in 2D, "
            "mm in 3D), e.g. half a body length"
        )
    if a.crossing_radius is not None and a.n_objects is None:
        raise Zf3dError(
            f"--crossing-radius {a.crossing_radius} needs --n-objects (the known number of "
            "fish): without it the result's points at the rows left out count as false "
            "positives"
        )
    if a.crossing_radius is not None:
        partners = crossing_partners(gt, a.crossing_radius, cols=position_columns(res, gt))
        log.info("%s: %d crossing-partner rows left out", a.gt, int(partners.sum()))
        gt = gt[~partners]
    metrics = evaluate(res, gt, a.threshold, frames=a.frames, n_objects=a.n_objects)
    print(format_table(metrics))
    if a.json:
        _write_json({"result": str(a.result), "gt": str(a.gt), **metrics}, Path(a.json))


def cmd_evaluate_experiment(a) -> None:
    from zf3d.evaluate import evaluate, format_table
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import read_table

    p = _params(a.params, "evaluate")
    exp = load_experiment(a.experiment)
    out = Path(a.out)
    report = {}
    if exp.stereo:
        res = read_table(out / "tracks3d.csv", ["frame", "id", "x", "y", "z"])
        gt = read_table(exp.gt_dir / "tracks3d.csv", ["frame", "id", "x", "y", "z"])
        report["3d"] = evaluate(res, gt, float(p.get("threshold_mm", 10.0)))
        report["3d"]["threshold_unit"] = "mm"
        log.info(
            "3D (threshold %.1f mm):\n%s", report["3d"]["threshold"], format_table(report["3d"])
        )
    else:
        for v in exp.views:
            res = read_table(out / "tracks2d" / f"{v}.csv", ["frame", "id", "x", "y"])
            gt = read_table(exp.gt_dir / "tracks2d" / f"{v}.csv", ["frame", "id", "x", "y"])
            report[v] = evaluate(res, gt, float(p.get("threshold_px", 5.0)))
            report[v]["threshold_unit"] = "px"
            log.info(
                "%s (threshold %.1f px):\n%s", v, report[v]["threshold"], format_table(report[v])
            )
    _write_json(report, out / "evaluation.json")


def cmd_import_3dzef(a) -> None:
    from zf3d.io.zef import import_sequence

    out = import_sequence(a.sequence, a.out_experiment, n_water=a.n_water)
    log.info("experiment written to %s; run: zf3d run %s --out RESULTS", out, out)


def cmd_relabel2d(a) -> None:
    from zf3d.fuse3d import relabel_2d
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import read_table, write_table

    exp = load_experiment(a.experiment)
    if a.view not in exp.views:
        raise Zf3dError(f"{exp.root / 'experiment.yaml'}: no view {a.view!r} (views: {exp.views})")
    out = Path(a.out)
    fused = read_table(out / "tracks3d.csv", ["frame", "id", f"id_{a.view}"])
    t2 = read_table(out / "tracks2d" / f"{a.view}.csv", ["frame", "id", "x", "y"])
    res = relabel_2d(t2, fused, a.view)
    dest = out / "tracks2d_3d" / f"{a.view}.csv"
    write_table(res, dest)
    log.info(
        "%s: %d of %d rows carry a 3D identity -> %s",
        a.view,
        int((res["id"] >= 0).sum()),
        len(res),
        dest,
    )


def cmd_planar(a) -> None:
    from zf3d import planar
    from zf3d.io.calibration import read_calibration
    from zf3d.io.experiment import load_experiment
    from zf3d.io.tables import atomic_path, read_table, write_table

    exp = load_experiment(a.experiment)
    if exp.stereo:
        raise Zf3dError(
            f"{exp.root / 'experiment.yaml'}: planar is for one view, this experiment has "
            f"{exp.views}; its 3D tracks come from zf3d fuse3d"
        )
    p = planar.params_with_defaults(_params(a.params, "planar"))
    out = Path(a.out)
    view = exp.views[0]
    group = read_calibration(out / "calibration.yaml").subset([view])
    tracks = read_table(out / "tracks2d" / f"{view}.csv", ["frame", "id", "x", "y"])
    plane = planar.tracks_on_plane(tracks, group[view], group.world, p["z_mm"])
    write_table(plane, out / "tracksplane.csv")
    meta = {
        "file": "tracksplane.csv",
        "frame": group.world,
        "frame_description": f"world frame {group.world} of experiment.yaml; positions on "
        f"its plane z = {p['z_mm']:g} mm",
        "units": {"x,y": "mm"},
        "z_mm": p["z_mm"],
        "views": [view],
        "calibration": "calibration.yaml",  # next to this file
    }
    with atomic_path(out / "tracksplane.meta.yaml") as tmp:
        tmp.write_text(yaml.safe_dump(meta, sort_keys=False))
    ok = plane["x"].notna()
    log.info(
        "tracksplane: %d rows, x %.1f..%.1f mm, y %.1f..%.1f mm on z = %g mm",
        len(plane),
        plane.loc[ok, "x"].min(),
        plane.loc[ok, "x"].max(),
        plane.loc[ok, "y"].min(),
        plane.loc[ok, "y"].max(),
        p["z_mm"],
    )


def _meta(meta_path: Path) -> dict:
    """``tracks3d.meta.yaml`` as a dict ({} when there is none)."""
    from zf3d.io.experiment import load_yaml

    return load_yaml(meta_path) if meta_path.is_file() else {}


def _up3d(meta_path: Path) -> tuple[float, float, float]:
    """Up in the 3D frame: towards the first camera (assumed above the tank) in a camera
    frame, +z in a world frame given by the experiment."""
    meta = _meta(meta_path)
    return (
        (0.0, 0.0, -1.0)
        if str(meta.get("frame", "camera:")).startswith("camera:")
        else (
            0.0,
            0.0,
            1.0,
        )
    )


def cmd_report(a) -> None:
    from zf3d.io.experiment import load_experiment, load_yaml
    from zf3d.io.tables import TRACKS2D_COLUMNS, TRACKS3D_COLUMNS, atomic_path, read_table
    from zf3d.io.video import FrameSource
    from zf3d.report import build_report, report_runtimes

    exp = load_experiment(a.experiment)
    out = Path(a.out)
    sources = [FrameSource(exp.video(v)) for v in exp.views if exp.video(v)]
    tracks2d = {
        v: read_table(out / "tracks2d" / f"{v}.csv", TRACKS2D_COLUMNS)
        for v in exp.views
        if exp.video(v) is not None  # views from external detections are linked in 3D
    }
    t3 = out / "tracks3d.csv"
    tracks3d = read_table(t3, TRACKS3D_COLUMNS) if exp.stereo and t3.is_file() else None
    summary = out / "summary.csv"
    calib = out / "calibration.yaml"
    qc = out / "calibration_qc.png"
    ev = out / "evaluation.json"
    text = build_report(
        exp.name,
        exp.fish,
        tracks2d,
        tracks3d,
        summary=pd.read_csv(summary) if summary.is_file() else None,
        calibration=load_yaml(calib) if calib.is_file() else None,
        calibration_png=qc.read_bytes() if qc.is_file() else None,
        evaluation=json.loads(ev.read_text()) if ev.is_file() else None,
        fps=exp.fps or next((s.fps for s in sources if s.fps), None),
        up3d=_up3d(out / "tracks3d.meta.yaml"),
        method3d=_meta(out / "tracks3d.meta.yaml").get("method"),
    )
    dest = out / "report.html"
    runtimes = _rule_runtimes(out / "logs")
    text = text.replace("<!--runtimes-->", report_runtimes(runtimes))
    with atomic_path(dest) as tmp:
        tmp.write_text(text, encoding="utf-8")
    log.info("wrote %s (%.1f MB)", dest, dest.stat().st_size / 1e6)
    # the experiment's final summary line
    n_frames = max((int(t["frame"].max()) + 1 for t in tracks2d.values() if len(t)), default=0)
    cov = pd.read_csv(summary)["coverage"].mean() * 100 if summary.is_file() else float("nan")
    log.info(
        "%s: %d fish, %d frames, %s, mean coverage %.1f %%, rules %.0f s in all",
        exp.name,
        exp.fish,
        n_frames,
        "stereo" if exp.stereo else "monocular",
        cov,
        sum(runtimes.values()),
    )


def _rule_runtimes(log_dir: Path) -> dict[str, float]:
    """Seconds per rule log (``zf3d ... done in X s``, the last one of each log)."""
    import re

    out = {}
    for path in sorted(log_dir.glob("*.log")) if log_dir.is_dir() else []:
        hits = re.findall(r"zf3d \S+ done in ([0-9.]+) s", path.read_text(errors="replace"))
        if hits:
            out[path.stem] = float(hits[-1])
    return out


def cmd_run(a) -> None:
    from zf3d.io.experiment import load_experiment

    exp = load_experiment(a.experiment)
    snakefile = Path(__file__).resolve().parents[1] / "Snakefile"
    if not snakefile.is_file():
        raise Zf3dError(
            f"{snakefile}: the workflow is not next to the package; install zf3d from its "
            "repository with pip install -e ."
        )
    out = Path(a.out).resolve()
    configfile = ["--configfile", str(Path(a.configfile).resolve())] if a.configfile else []
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "--snakefile",
        str(snakefile),
        "--cores",
        str(a.cores),
        "--rerun-incomplete",  # a run killed half-way resumes
        *configfile,
        "--config",
        f"experiments={exp.root}",
        f"outdir={out}",
    ]
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    log.info("running: %s", " ".join(cmd))
    rc = subprocess.call(cmd, env=env)
    if rc != 0:
        raise Zf3dError(f"snakemake failed (exit {rc}) for {exp.root}; see the logs in {out}/logs")


# -- parser ---------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="zf3d", description="Track zebrafish in 2D and 3D.")
    ap.add_argument("--version", action="version", version=f"zf3d {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    def stage(name, func, help_, exp=True, out=True):
        p = sub.add_parser(name, help=help_, description=help_)
        if exp:
            p.add_argument("experiment", help="experiment directory (holding experiment.yaml)")
        if out:
            p.add_argument("--out", required=True, help="results folder of this experiment")
        p.add_argument("--log", help="also write the log to this file")
        p.add_argument("-v", "--verbose", action="store_true")
        p.set_defaults(func=func)
        return p

    p = stage(
        "synth",
        cmd_synth,
        "write a synthetic experiment (videos, board images, truth)",
        exp=False,
        out=False,
    )
    p.add_argument("out", help="experiment directory to create")
    p.add_argument("--fish", type=int, default=5, help="number of fish (default 5)")
    p.add_argument("--frames", type=int, default=600, help="video frames (default 600)")
    p.add_argument("--mono", action="store_true", help="top view only (default: top and front)")
    p.add_argument(
        "--seed", type=int, default=0, help="the one random seed: same seed, same files (0)"
    )
    p.add_argument("--width", type=int, default=640, help="image width, px (default 640)")
    p.add_argument("--height", type=int, default=512, help="image height, px (default 512)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate, 1/s (default 30)")

    p = stage(
        "check", cmd_check, "check an experiment folder: its settings, videos and frames",
        out=False,
    )  # fmt: skip
    p.add_argument("--out", help="write what was found to this YAML file")
    p.add_argument(
        "--fuse3d-method",
        choices=["auto", "link", "track3d"],
        help="the 3D method the workflow will run (track3d needs every view's video; auto "
        "runs track3d where every view has one, else link)",
    )

    for name, func, help_ in [
        (
            "calibrate",
            cmd_calibrate,
            "calibrate the cameras from board images -> OUT/calibration.yaml",
        ),
        ("export", cmd_export, "Parquet, kinematics, movement netCDF, summary, figure"),
        (
            "evaluate-experiment",
            cmd_evaluate_experiment,
            "score OUT's tracks against EXP/gt -> OUT/evaluation.json",
        ),
    ]:
        p = stage(name, func, help_)
        p.add_argument("--params", help="the stage's config section, as JSON or a YAML file")
        if name == "export":
            p.add_argument(
                "--what",
                help="only this part: summary, tracks3d or tracks2d/VIEW (default: all)",
            )
        if name == "calibrate":
            p.add_argument(
                "--compare",
                help="report the intrinsics and pose difference to this calibration (calibration"
                ".yaml, anipose .toml or a 3D-ZeF folder) -> OUT/calibration_compare.csv",
            )

    p = stage(
        "track2d", cmd_track2d, "track one view with the particle filter -> OUT/tracks2d/VIEW.csv"
    )
    p.add_argument("--view", required=True)
    p.add_argument("--params", help="the track2d config section, as JSON or a YAML file")
    p.add_argument(
        "--workers",
        type=int,
        help="processes for chunked tracking (overrides track2d.workers; needs chunk_frames)",
    )
    p.add_argument(
        "--chunk",
        type=int,
        help="track only chunk K of chunk_frames (a cluster job) -> OUT/tracks2d/chunks/VIEW.K.csv",
    )
    p.add_argument(
        "--join",
        nargs="+",
        metavar="CHUNK_CSV",
        help="join the chunks' tables (in order) and stitch them -> OUT/tracks2d/VIEW.csv",
    )

    p = stage(
        "overlay",
        cmd_overlay,
        "draw the 2D tracks on the view's video -> OUT.mp4 and a still OUT.png",
        out=False,
    )
    p.add_argument("tracks2d", help="2D track table (OUT/tracks2d/VIEW.csv)")
    p.add_argument("--view", required=True)
    p.add_argument("--out", required=True, help="output video (.mp4); the still goes to OUT.png")
    p.add_argument("--trail", type=int, default=30, help="trail length, frames (0: none)")
    p.add_argument("--start", type=int, default=0, help="first frame drawn, 0-based")
    p.add_argument("--frames", type=int, help="number of frames drawn (default: to the end)")
    p.add_argument("--scale", type=float, default=1.0, help="output size / video size")

    p = stage(
        "fit-motion",
        cmd_fit_motion,
        "fit the motion parameters (sigma_v, turning sigmas, d) to a 2D track table",
        exp=False,
        out=False,
    )
    p.add_argument("tracks2d", help="2D track table (OUT/tracks2d/VIEW.csv)")
    p.add_argument("--out", help="write the track2d parameters to this YAML (a --params file)")
    p.add_argument("--figure", help="write the histograms with the fits to this PNG")
    p.add_argument("--fps", type=float, help="frame rate, frames/s (adds the speed in px/s)")
    p.add_argument("--min-len", type=int, default=10, help="shortest confident segment, frames")

    p = stage(
        "fuse3d",
        cmd_fuse3d,
        "associate views, triangulate, link (method link) or follow the fish through the "
        "videos in 3D (method track3d; the default auto runs it where every view has a "
        "video), smooth -> OUT/tracks3d.csv",
    )
    p.add_argument("--params", help="the fuse3d config section, as JSON or a YAML file")
    p.add_argument(
        "--detect-params",
        help="the track2d config section (method track3d detects fish in the videos as it does)",
    )
    p.add_argument("--calibration", help="calibration.yaml (default OUT/calibration.yaml)")
    p.add_argument("--tracks2d", help="folder of VIEW.csv 2D tracks (default OUT/tracks2d)")

    p = stage(
        "evaluate",
        cmd_evaluate,
        "CLEAR-MOT and identity metrics of RESULT against GT",
        exp=False,
        out=False,
    )
    p.add_argument("result")
    p.add_argument("gt")
    p.add_argument(
        "--threshold", type=float, required=True, help="match distance (mm in 3D, px in 2D)"
    )
    p.add_argument("--json", help="also write the metrics to this JSON file")
    p.add_argument(
        "--frames",
        choices=["all", "gt"],
        default="all",
        help="score all frames or only the truth's",
    )
    p.add_argument(
        "--n-objects",
        type=int,
        help="known number of objects: in frames where GT has fewer, as many unmatched "
        "predictions are not scored (objects the truth leaves out, e.g. during crossings)",
    )
    p.add_argument(
        "--crossing-radius",
        type=float,
        help="also leave out GT rows within this distance of where a fish GT drops is "
        "expected (the other fish of a crossing, kept at the merged blob's centre); "
        "use with --n-objects",
    )

    p = stage(
        "relabel2d",
        cmd_relabel2d,
        "stereo: a view's 2D tracks with the 3D identities -> OUT/tracks2d_3d/VIEW.csv",
    )
    p.add_argument("--view", required=True)

    p = stage(
        "planar",
        cmd_planar,
        "monocular: map the 2D tracks onto the tank plane of the world frame -> "
        "OUT/tracksplane.csv (mm)",
    )
    p.add_argument("--params", help="the planar config section (z_mm), as JSON or a YAML file")

    stage(
        "report",
        cmd_report,
        "write the experiment's self-contained HTML QC report (OUT/report.html)",
    )

    p = stage(
        "import-3dzef",
        cmd_import_3dzef,
        "turn a 3D-ZeF sequence (gt.txt + calibrations) into an experiment with detections",
        exp=False,
        out=False,
    )
    p.add_argument("sequence", help="3D-ZeF sequence folder (gt.txt, camN_*.json)")
    p.add_argument("out_experiment", help="experiment directory to create")
    p.add_argument("--n-water", type=float, default=1.33, help="refractive index of the water")

    p = stage("run", cmd_run, "every stage for one experiment, through Snakemake")
    p.add_argument("--cores", type=int, default=2)
    p.add_argument(
        "--configfile", help="workflow config (default: the repository's config/config.yaml)"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(getattr(args, "log", None), getattr(args, "verbose", False))
    t0 = time.perf_counter()
    try:
        args.func(args)
        # the report reads this line back from every rule's log (runtimes)
        log.info("zf3d %s done in %.1f s", args.command, time.perf_counter() - t0)
    except Zf3dError as exc:
        root = logging.getLogger()
        root.handlers = [h for h in root.handlers if isinstance(h, logging.FileHandler)]
        if not root.handlers:  # else logging's last-resort handler prints it a second time
            root.addHandler(logging.NullHandler())
        log.error("%s", exc)  # into the rule's log file; the console gets one line below
        print(f"zf3d {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return 0

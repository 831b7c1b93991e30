"""What the Snakefile needs to know about the experiments, computed here so the Snakefile
stays free of logic."""

from __future__ import annotations

import json
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import yaml

from zf3d.errors import Zf3dError
from zf3d.export import export_paths
from zf3d.io.experiment import Experiment, find_experiments, load_experiment, validate

# The workflow's config schema (defaults and meanings); the CLI checks --params against
# its sections too.
CONFIG_SCHEMA = Path(__file__).resolve().parents[1] / "config" / "schema.yaml"
CONFIG_SOURCE = "workflow config (config/config.yaml, --configfile, --config)"


@dataclass(frozen=True)
class Target:
    """One experiment and the folder its results go to."""

    exp: Experiment
    out: str
    overlay: bool = False  # config overlay.enabled: overlay videos of the views
    chunk_frames: int = 0  # > 0: track2d.chunk_jobs, each chunk of a video its own job
    chunk_overlap: int = 300  # track2d.chunk_overlap (its schema default)

    @property
    def root(self) -> Path:
        return self.exp.root

    def track2d_chunks(self, view: str) -> list[str]:
        """The chunk tables tracked as separate jobs for ``view`` (none: one job)."""
        if self.chunk_frames <= 0 or self.exp.video(view) is None:
            return []
        from zf3d.io.video import view_sources
        from zf3d.track2d import chunk_spans

        try:
            n = len(view_sources(self.exp)[view])
        except Zf3dError:
            return []  # the view's track2d job then fails with this error, on its own
        spans = chunk_spans(n, self.chunk_frames, self.chunk_overlap)
        if len(spans) == 1:
            return []
        return [str(chunk_table(self.out, view, k)) for k in range(len(spans))]

    @property
    def has_gt3d(self) -> bool:
        return (self.exp.gt_dir / "tracks3d.csv").is_file()

    @property
    def has_gt2d(self) -> bool:
        return all((self.exp.gt_dir / "tracks2d" / f"{v}.csv").is_file() for v in self.exp.views)

    @property
    def calibrate(self) -> bool:
        """Calibrate when there are board images for every view, or a calibration given."""
        return self.exp.has_calibration_images or (self.exp.root / "calibration.yaml").is_file()

    @property
    def planar(self) -> bool:
        """Monocular with a calibrated tank frame: tracks also in mm on the tank plane."""
        return not self.exp.stereo and self.calibrate and bool(self.exp.config.get("world"))

    def final_tracks(self) -> list[str]:
        """The tracks the export and evaluation read: 3D for stereo, else 2D per view."""
        if self.exp.stereo:
            return [f"{self.out}/tracks3d.csv"]
        return [f"{self.out}/tracks2d/{v}.csv" for v in self.exp.views]

    def export_kinds(self) -> list[str]:
        """Track tables that get Parquet / kinematics / netCDF exports.

        Views tracked from external detections have no 2D identities (they are linked in
        3D), so only views with a video get 2D exports.
        """
        views = [f"tracks2d/{v}" for v in self.exp.views if self.exp.video(v) is not None]
        plane = ["tracksplane"] if self.planar else []
        return (["tracks3d"] if self.exp.stereo else []) + plane + views

    def report_inputs(self) -> list[str]:
        """What the report reads: tracks, summary, calibration, evaluation (when made)."""
        o = self.out
        files = [f"{o}/tracks2d/{v}.csv" for v in self.exp.views] + self.final_tracks()
        files.append(f"{o}/summary.csv")
        if self.calibrate:
            files.append(f"{o}/calibration.yaml")
        if self.has_gt3d if self.exp.stereo else self.has_gt2d:
            files.append(f"{o}/evaluation.json")
        return list(dict.fromkeys(files))

    def files(self) -> list[str]:
        """Every file of the output contract for this experiment."""
        o, e = self.out, self.exp
        files = [f"{o}/tracks2d/{v}.csv" for v in e.views]
        files += [f"{o}/summary.csv", f"{o}/report.html"]
        for kind in self.export_kinds():
            files += [str(p) for p in export_paths(o, kind).values()]
        if self.calibrate:
            files.append(f"{o}/calibration.yaml")
        if e.stereo:
            files += [f"{o}/tracks3d.csv"]
            # views linked in 2D (with a video) also get their tracks with the 3D ids
            files += [f"{o}/tracks2d_3d/{v}.csv" for v in e.views if e.video(v) is not None]
            if self.has_gt3d:
                files.append(f"{o}/evaluation.json")
        elif self.has_gt2d:
            files.append(f"{o}/evaluation.json")
        if self.planar:
            files += [f"{o}/tracksplane.csv", f"{o}/tracksplane.meta.yaml"]
        if self.overlay:
            files += [f"{o}/overlay/{v}.mp4" for v in e.views if e.video(v) is not None]
        return files


@dataclass(frozen=True)
class Unloadable:
    """An experiment that cannot run (its folder does not load, or a stereo experiment has
    no calibration): its one job, ``check``, fails with the error.

    So one bad experiment fails on its own, and with ``--keep-going`` the others of the run
    still complete, instead of the whole workflow failing while Snakemake parses it.
    """

    root: Path
    out: str
    error: str

    def files(self) -> list[str]:
        return [f"{self.out}/check.yaml"]


def chunk_table(out: str | Path, view: str, k: int) -> Path:
    """Where the job of chunk ``k`` of ``view`` writes its tracks."""
    return Path(out) / "tracks2d" / "chunks" / f"{view}.{k}.csv"


def check_calibration(exp: Experiment) -> None:
    """A stereo experiment needs its cameras calibrated: board images or a calibration.

    Raises
    ------
    Zf3dError
        Naming the views without board images.
    """
    if not exp.stereo or (exp.root / "calibration.yaml").is_file():
        return
    missing = [v for v in exp.views if exp.calib_source(v) is None]
    if missing:
        raise Zf3dError(
            f"{exp.root / 'calib'}: no board images for view(s) {', '.join(missing)} of a stereo "
            f"experiment; add calib/{missing[0]}/*.png (or calib/{missing[0]}.mp4) for every "
            "view, or a ready calibration.yaml"
        )


def fuse3d_method(exp: Experiment, method: str | None) -> str:
    """The 3D method ``fuse3d`` runs on the stereo experiment ``exp`` for ``fuse3d.method``
    (default ``auto``): :func:`zf3d.fuse3d.resolve_method` with whether every view has a
    video.

    Raises
    ------
    Zf3dError
        ``track3d`` on a stereo experiment with views of detections only: names the views
        and the setting to change.
    """
    from zf3d.fuse3d import resolve_method

    no_video = [v for v in exp.views if exp.video(v) is None]
    if method == "track3d" and no_video:
        raise Zf3dError(
            f"fuse3d.method track3d reads every view's video, and view(s) {no_video} of "
            f"{exp.root / 'experiment.yaml'} have only detections; set fuse3d.method: link "
            "(or auto) in the workflow config (or --params)"
        )
    return resolve_method(method or "auto", not no_video)


def targets(config: dict) -> dict[str, Target | Unloadable]:
    """Output folder -> :class:`Target` (or :class:`Unloadable`) for every experiment of the
    workflow config.

    ``config["outdir"]`` (used by ``zf3d run``) sends a single experiment straight to that
    folder; otherwise each experiment goes to ``<results>/<name>``.
    """
    roots = find_experiments(config["experiments"])
    overlay = bool(config.get("overlay", {}).get("enabled", False))
    t2d = config.get("track2d", {})
    chunk_frames = int(t2d.get("chunk_frames", 0)) if t2d.get("chunk_jobs") else 0
    if chunk_frames and t2d.get("fit_motion"):
        raise Zf3dError(
            "config: track2d.chunk_jobs and track2d.fit_motion exclude each other (the motion "
            "fit needs the whole video); set one of them to false"
        )
    if config.get("outdir"):
        if len(roots) != 1:
            raise ValueError("outdir is only for a single experiment")
        outs = [str(config["outdir"])]
    else:
        res = str(config["results"]).rstrip("/")
        outs = [f"{res}/{Path(r).resolve().name}" for r in roots]
    tgts: dict[str, Target | Unloadable] = {}
    for root, out in zip(roots, outs, strict=True):
        try:
            exp = load_experiment(root)
            check_calibration(exp)
            if exp.stereo:
                fuse3d_method(exp, config.get("fuse3d", {}).get("method"))
            overlap = int(t2d.get("chunk_overlap", Target.chunk_overlap))
            tgts[out] = Target(exp, out, overlay, chunk_frames, overlap)
        except Zf3dError as err:
            tgts[out] = Unloadable(Path(root), out, str(err))
    return tgts


def out_regex(tgts: dict[str, Target]) -> str:
    """Wildcard constraint matching exactly the known output folders."""
    return "|".join(re.escape(o) for o in tgts) or "(?!)"


def join_arg(chunks: list[str]) -> str:
    """``--join`` and the chunk tables, quoted for the shell ("" without chunks)."""
    return " ".join(["--join", *map(shlex.quote, chunks)]) if chunks else ""


def json_arg(section) -> str:
    """A config section as compact JSON for ``--params``."""
    return json.dumps(section, sort_keys=True, separators=(",", ":"))


def video_input(tgt: Target, view: str) -> list[str]:
    src = tgt.exp.video(view)
    det = tgt.exp.detections(view)
    return [str(p) for p in (src, det) if p is not None]


def fuse3d_videos(tgt: Target, config: dict) -> list[str]:
    """The videos ``fuse3d`` reads: every view's where it runs ``track3d``, else none."""
    if fuse3d_method(tgt.exp, config["fuse3d"]["method"]) != "track3d":
        return []
    return [str(tgt.exp.video(v)) for v in tgt.exp.views]


DETECT_KEYS = ("background_frames", "polarity", "threshold", "min_area_px")


def fuse3d_detect_arg(tgt: Target, config: dict) -> str:
    """``--detect-params`` of ``fuse3d``: the ``track2d`` detection settings, which
    ``track3d`` detects with; empty otherwise, so that only what a method reads reruns it
    when changed."""
    if fuse3d_method(tgt.exp, config["fuse3d"]["method"]) != "track3d":
        return ""
    detect = {k: config["track2d"][k] for k in DETECT_KEYS if k in config["track2d"]}
    return "--detect-params " + shlex.quote(json_arg(detect))


# experiment.yaml keys that only describe the recording: editing them reruns nothing
DESCRIPTIVE_KEYS = ("notes", "tank_mm")


def settings_arg(tgt: Target) -> str:
    """``experiment.yaml``'s settings as compact JSON, without :data:`DESCRIPTIVE_KEYS`.

    The rules that read the file take this as a ``params:`` entry instead of the file as an
    input: a changed setting (``fish``, ``arena``, ...) reruns them through Snakemake's
    params trigger, and an edited note or a new comment reruns nothing.
    """
    return json_arg({k: v for k, v in tgt.exp.config.items() if k not in DESCRIPTIVE_KEYS})


def calib_inputs(tgt: Target) -> list[str]:
    given = tgt.exp.root / "calibration.yaml"
    if given.is_file():
        return [str(given)]
    return [str(tgt.exp.calib_source(v)) for v in tgt.exp.views]


def exp_dir(tgt: Target | Unloadable) -> str:
    return str(Path(tgt.root))


def export_outputs(kind: str) -> list[str]:
    """Output patterns of the exports of one track table (``{out}`` stays a wildcard)."""
    return [str(p) for p in export_paths("{out}", kind).values()]


def config_schema(path: str | Path = CONFIG_SCHEMA) -> dict:
    """The workflow's JSON schema (``config/schema.yaml``) as a dict."""
    return yaml.safe_load(Path(path).read_text())


def validate_config(config: dict, schema_path: str | Path = CONFIG_SCHEMA) -> None:
    """Check the workflow config in one line per error, before Snakemake fills the defaults.

    ``snakemake --config key='{a: 1}'`` hands nested values over as strings: a string
    where the schema wants a number or a boolean is read as YAML first, so ``'1000'``
    counts as 1000.

    Raises
    ------
    Zf3dError
        The first invalid value, with its key path (and the allowed keys for an unknown
        one).
    """
    schema = config_schema(schema_path)
    coerce_strings(config, schema)
    validate(config, schema, Path(CONFIG_SOURCE))


def check_section(params: dict, section: str, source: str) -> None:
    """Check one config section (a stage's ``--params``) against the workflow schema.

    Raises
    ------
    Zf3dError
        As :func:`validate_config`, naming ``source`` and the section.
    """
    if not CONFIG_SCHEMA.is_file():  # an installed copy without the repository
        return
    schema = config_schema()["properties"][section]
    validate(params, schema, Path(f"{source} ({section} section)"))


_SCALARS = {"integer": (int,), "number": (int, float), "boolean": (bool,), "null": (type(None),)}


def coerce_strings(data, schema: dict):
    """Replace, in place, strings where ``schema`` wants numbers or booleans by their YAML
    value (when it has the wanted type); returns the (possibly new) value."""
    if isinstance(data, dict):
        props = schema.get("properties", {})
        for k, v in data.items():
            if k in props:
                data[k] = coerce_strings(v, props[k])
        return data
    if isinstance(data, list) and isinstance(schema.get("items"), dict):
        for i, v in enumerate(data):
            data[i] = coerce_strings(v, schema["items"])
        return data
    types = schema.get("type", [])
    types = [types] if isinstance(types, str) else list(types)
    if isinstance(data, str) and "string" not in types:
        wanted = tuple(t for name in types for t in _SCALARS.get(name, ()))
        if wanted:
            try:
                value = yaml.safe_load(data)
            except yaml.YAMLError:
                return data
            if isinstance(value, wanted) and (bool in wanted or not isinstance(value, bool)):
                return value
    return data

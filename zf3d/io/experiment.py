"""The experiment directory: the input contract of zf3d.

::

    EXP/
      experiment.yaml            fish (required), fps, views, board, interfaces, world
      videos/<view>.<mp4|avi|mkv|mov>  or  videos/<view>/  (numbered images)
      calib/<view>/*.<png|jpg>   board images (same stem in two views = same instant)
                                 or calib/<view>.<video>
      detections/<view>.csv      optional external detections (frame,x,y[,major,minor,angle])
      gt/                        optional ground truth (tracks3d.csv, tracks2d/<view>.csv)
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import jsonschema
import yaml

from zf3d.errors import Zf3dError

VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov")
# as the views of experiment.schema.yaml: view names become file and rule names
VIEW_NAME = re.compile(r"^[A-Za-z0-9_-]+$")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".pgm", ".tif", ".tiff", ".bmp")
BOARDS_DIR = Path(__file__).resolve().parents[2] / "calib" / "boards"


def one_line(text: str, limit: int = 300) -> str:
    """``text`` with its whitespace runs (newlines included) collapsed, cut to ``limit`` chars.

    Error messages quote values and third-party messages; the CLI reports one line.
    """
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def short(value, limit: int = 60) -> str:
    """A one-line ``repr`` of ``value`` for error messages, at most ``limit`` chars."""
    return one_line(repr(value), limit)


def read_text(path: Path, what: str = "text") -> str:
    """The UTF-8 text of ``path``, with a one-line :class:`Zf3dError` for other encodings."""
    path = Path(path)
    if not path.is_file():
        raise Zf3dError(f"{path}: file not found")
    data = path.read_bytes()
    try:
        # a byte-order mark (Windows editors) is not part of the text
        return data.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as exc:
        raise Zf3dError(
            f"{path}: not UTF-8 {what} (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
            "save the file as UTF-8"
        ) from exc


def load_yaml(path: Path) -> dict:
    """Read a YAML mapping, with a one-line error naming the file."""
    path = Path(path)
    text = read_text(path, "YAML")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" (line {line + 1})" if line is not None else ""
        problem = getattr(exc, "problem", None)
        why = f": {one_line(problem, 100)}" if problem else ""
        raise Zf3dError(f"{path}: not valid YAML{where}{why}; fix the syntax") from exc
    except RecursionError as exc:
        # PyYAML composes nested collections recursively
        raise Zf3dError(f"{path}: YAML nested too deeply to read; flatten it") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise Zf3dError(f"{path}: expected a mapping of keys to values, got {type(data).__name__}")
    return data


def schema(name: str) -> dict:
    """A JSON schema shipped with the package (``zf3d/schemas/NAME.schema.yaml``)."""
    text = resources.files("zf3d").joinpath(f"schemas/{name}.schema.yaml").read_text()
    return yaml.safe_load(text)


def _path_key(p) -> tuple:
    # YAML keys may be ints or strings side by side, which do not compare
    return (0, p, "") if isinstance(p, int) else (1, 0, str(p))


def validate(data: dict, schema_: dict, path: Path) -> None:
    """Validate ``data`` against ``schema_``; raise a one-line :class:`Zf3dError`."""
    validator = jsonschema.Draft202012Validator(schema_)
    errors = sorted(validator.iter_errors(data), key=lambda e: [_path_key(p) for p in e.path])
    if not errors:
        return
    err = errors[0]
    where = "/".join(str(p) for p in err.path) or "(top level)"
    message = one_line(err.message, 200)
    if err.validator == "additionalProperties":
        allowed = sorted(err.schema.get("properties", {}))
        raise Zf3dError(
            f"{path}: {message} at {one_line(where, 100)}; allowed keys: {', '.join(allowed)}"
        )
    if err.validator in ("oneOf", "anyOf") and "description" in err.schema:
        # a value of several accepted forms: say which forms, not which sub-schema failed
        got = one_line(repr(err.instance), 80)
        raise Zf3dError(
            f"{path}: {one_line(where, 100)}: {got}; expected {err.schema['description']}"
        )
    if err.validator == "required":
        if err.path:  # a required key of a nested mapping (e.g. world references)
            raise Zf3dError(f"{path}: {one_line(where, 100)}: {message}; add it")
        raise Zf3dError(f"{path}: {message}; add it (e.g. 'fish: 5')")
    # a wrong value: say what the key is for, so the fix is in the line
    what = err.schema.get("description") if isinstance(err.schema, dict) else None
    fix = ""
    if what and err.path:
        what = one_line(what, 120).rstrip(".")
        fix = f"; set {err.path[-1]} to {_expected(err)}: {what[:1].lower()}{what[1:]}"
    raise Zf3dError(f"{path}: {one_line(where, 100)}: {message}{fix}")


def _expected(err) -> str:
    """What a value that failed ``err`` should be, in words (for the fix of a message)."""
    sch = err.schema
    kind = {"integer": "an integer", "number": "a number", "string": "a string",
            "boolean": "true or false", "array": "a list", "object": "a mapping"}  # fmt: skip
    words = kind.get(sch["type"], "a value") if isinstance(sch.get("type"), str) else "a value"
    lo = sch.get("minimum", sch.get("exclusiveMinimum"))
    hi = sch.get("maximum", sch.get("exclusiveMaximum"))
    if lo is not None and hi is not None:
        words += f" from {lo} to {hi}"
    elif lo is not None:
        words += f" {'>' if 'exclusiveMinimum' in sch else '>='} {lo}"
    if "enum" in sch:
        words = "one of " + ", ".join(map(str, sch["enum"]))
    return words


def check_finite(data, path: Path, where: str = "") -> None:
    """Raise a one-line :class:`Zf3dError` for the first NaN, infinite or float-overflowing
    number in the (nested) ``data``.

    JSON schema ``type: number`` lets ``.nan`` and ``.inf`` through (and integers too large
    for a float, which later fail to convert); none is a meaningful setting.
    """
    if isinstance(data, dict):
        for k, v in data.items():
            check_finite(v, path, f"{where}/{k}" if where else str(k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            check_finite(v, path, f"{where}/{i}" if where else str(i))
    elif isinstance(data, int | float) and not isinstance(data, bool):
        try:
            ok = math.isfinite(float(data))
        except OverflowError:
            ok = False
        if not ok:
            raise Zf3dError(
                f"{path}: {one_line(where or '(top level)', 100)}: {short(data, 40)} is not a "
                "finite number; give an ordinary number"
            )


def _numbered(paths: list[Path]) -> list[Path]:
    """Sort paths by the last number in their stem (frame_2 before frame_10)."""

    def key(p: Path):
        nums = re.findall(r"\d+", p.stem)
        return (int(nums[-1]) if nums else -1, p.name)

    return sorted(paths, key=key)


def image_files(folder: Path) -> list[Path]:
    """Image files of a folder in numeric order."""
    return _numbered([p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTS])


@dataclass
class Experiment:
    """A validated experiment directory.

    Attributes
    ----------
    root : Path
        The experiment directory.
    name : str
        Its folder name, used for ``results/<name>/``.
    fish : int
        Number of fish.
    fps : float or None
        Frame rate from ``experiment.yaml``; None means "ask the video".
    views : list of str
        View names; the first defines the 3D frame.
    config : dict
        The validated ``experiment.yaml``.
    """

    root: Path
    name: str
    fish: int
    fps: float | None
    views: list[str]
    config: dict = field(default_factory=dict)

    @property
    def stereo(self) -> bool:
        return len(self.views) >= 2

    def video(self, view: str) -> Path | None:
        """The video file or image folder of ``view``, or None."""
        vdir = self.root / "videos"
        folder = vdir / view
        if folder.is_dir():
            return folder
        for ext in VIDEO_EXTS:
            for cand in (vdir / f"{view}{ext}", vdir / f"{view}{ext.upper()}"):
                _check_link(cand)
                if cand.is_file():
                    return cand
        return None

    def arena(self, view: str) -> list | str | None:
        """The arena of ``view`` from ``arena:``: a polygon ``[[x, y], ...]`` (px), ``"auto"``
        (a round arena found in the background, :func:`zf3d.detect.arena_polygon`), or None."""
        return (self.config.get("arena") or {}).get(view)

    def detections(self, view: str) -> Path | None:
        p = self.root / "detections" / f"{view}.csv"
        return p if p.is_file() else None

    def calib_source(self, view: str) -> Path | None:
        """``calib/<view>/`` (images) or ``calib/<view>.<video>``, or None."""
        cdir = self.root / "calib"
        if (cdir / view).is_dir():
            return cdir / view
        for ext in VIDEO_EXTS:
            if (cdir / f"{view}{ext}").is_file():
                return cdir / f"{view}{ext}"
        return None

    def image_size(self, view: str) -> tuple[int, int] | None:
        """The ``(width, height)`` of ``view``'s images in px, when the experiment says it.

        ``experiment.yaml`` has no image size. It comes, as for ``zf3d calibrate``, from a
        ``calibration.yaml`` given in the experiment directory (e.g. from ``zf3d
        import-3dzef``), else from the view's board images (``calib/<view>/`` or
        ``calib/<view>.<video>``: calibration takes the recording's camera mode as theirs).
        The view's own video is not consulted: a view with a video needs no size from here.

        Returns
        -------
        tuple of int or None
            None when neither says it (a detections-only view without calibration input),
            or the given calibration has no (non-zero) size for ``view``.

        Raises
        ------
        Zf3dError
            The given ``calibration.yaml`` is invalid or the first board image unreadable.
        """
        # lazy imports: both modules import this one
        from zf3d.io.calibration import read_calibration
        from zf3d.io.video import FrameSource

        given = self.root / "calibration.yaml"
        if given.is_file():
            group = read_calibration(given)
            if view not in group.names:
                return None
            w, h = group[view].image_size
            return (w, h) if w > 0 and h > 0 else None
        source = self.calib_source(view)
        return None if source is None else tuple(FrameSource(source).size)

    @property
    def has_calibration_images(self) -> bool:
        return all(self.calib_source(v) is not None for v in self.views)

    def board(self) -> dict:
        """The board spec, resolved from ``calib/boards/NAME.yaml`` when named."""
        spec = dict(self.config.get("board") or {})
        if "name" in spec:
            path = BOARDS_DIR / f"{spec['name']}.yaml"
            if not path.is_file():
                known = sorted(p.stem for p in BOARDS_DIR.glob("*.yaml"))
                raise Zf3dError(
                    f"{self.root / 'experiment.yaml'}: board name {spec['name']!r} is not in "
                    f"{BOARDS_DIR} (known: {', '.join(known) or 'none'})"
                )
            spec = {**load_yaml(path), **{k: v for k, v in spec.items() if k != "name"}}
        missing = [k for k in ("type", "cols", "rows", "square_mm") if k not in spec]
        if missing:
            raise Zf3dError(
                f"{self.root / 'experiment.yaml'}: board is missing {', '.join(missing)}; "
                "give e.g. board: {type: checkerboard, cols: 9, rows: 6, square_mm: 20}"
            )
        return spec

    @property
    def gt_dir(self) -> Path:
        return self.root / "gt"


def load_experiment(path: str | Path) -> Experiment:
    """Read and validate an experiment directory.

    Parameters
    ----------
    path : str or Path
        The experiment directory (or its ``experiment.yaml``).

    Raises
    ------
    Zf3dError
        Missing ``experiment.yaml`` or ``fish``, unknown keys, wrong types, NaN or infinite
        numbers, views without input.
    """
    root = Path(path)
    if root.name == "experiment.yaml":
        root = root.parent
    ypath = root / "experiment.yaml"
    if not root.is_dir():
        raise Zf3dError(f"{root}: experiment directory not found")
    if not ypath.is_file():
        raise Zf3dError(
            f"{ypath}: missing; every experiment directory needs an experiment.yaml "
            "with at least 'fish: N'"
        )
    cfg = load_yaml(ypath)
    validate(cfg, schema("experiment"), ypath)
    check_finite(cfg, ypath)
    views = cfg.get("views")
    if not views:
        found = set()
        for sub in ("videos", "detections"):
            d = root / sub
            if d.is_dir():
                for p in sorted(d.iterdir()):
                    if p.suffix.lower() in (*VIDEO_EXTS, ".csv"):
                        _check_link(p)
                    if p.is_dir() or p.suffix.lower() in (*VIDEO_EXTS, ".csv"):
                        name = p.stem if p.is_file() else p.name
                        if not VIEW_NAME.match(name):
                            raise Zf3dError(
                                f"{p}: the view name {name!r} (the file name without its "
                                "extension) may only hold letters, digits, _ and -; rename "
                                f"it, e.g. to {re.sub(r'[^A-Za-z0-9_-]+', '_', name)}{p.suffix}"
                            )
                        found.add(name)
        views = sorted(found)
        if not views:
            raise Zf3dError(
                f"{root}: no videos/<view>.mp4, videos/<view>/ or detections/<view>.csv found; "
                "add the recordings or list them under 'views:' in experiment.yaml"
            )
    exp = Experiment(
        root=root.resolve(),
        name=root.resolve().name,
        fish=int(cfg["fish"]),
        fps=float(cfg["fps"]) if "fps" in cfg else None,
        views=list(views),
        config=cfg,
    )
    for v in cfg.get("arena") or {}:
        if v not in exp.views:
            raise Zf3dError(
                f"{ypath}: arena names {v!r}, not one of the views ({', '.join(exp.views)}); "
                "remove it or fix the name"
            )
    for v in exp.views:
        if exp.video(v) is None and exp.detections(v) is None:
            raise Zf3dError(
                f"{root / 'videos'}: no video for view {v!r}; expected videos/{v}.mp4 "
                f"(or .avi/.mkv/.mov), a folder videos/{v}/ of images, or detections/{v}.csv"
            )
    return exp


def _check_link(path: Path) -> None:
    """A symbolic link whose target is missing is an error that names both."""
    if path.is_symlink() and not path.exists():
        raise Zf3dError(
            f"{path}: a symbolic link to {os.readlink(path)}, which does not exist; fix the "
            "link (or copy the recording there)"
        )


def find_experiments(spec: str | list[str]) -> list[Path]:
    """Resolve the workflow's ``experiments:`` setting to experiment directories.

    Parameters
    ----------
    spec : str or list of str
        Experiment directories, or folders whose subfolders holding an
        ``experiment.yaml`` are experiments.

    Returns
    -------
    list of Path
        Experiment directories, sorted within each folder; names must be unique.
    """
    items = [spec] if isinstance(spec, str) else list(spec)
    found: list[Path] = []
    for item in items:
        p = Path(item)
        if (p / "experiment.yaml").is_file():
            found.append(p)
        elif p.is_dir():
            found.extend(sorted(q.parent for q in p.glob("*/experiment.yaml")))
    names = [p.resolve().name for p in found]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise Zf3dError(f"experiments: two experiment directories share the name(s) {sorted(dup)}")
    return found

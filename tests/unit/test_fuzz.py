"""Fuzzed parsing: every file a user hands zf3d either parses into a valid result or fails
with a :class:`Zf3dError` whose message is one line naming the file; never a traceback.

Covers ``experiment.yaml`` (:func:`load_experiment`), ``calibration.yaml`` / JSON
(:func:`read_calibration`), anipose ``calibration.toml`` (:func:`read_anipose_toml`) and
``detections/<view>.csv`` (:func:`read_table`, :func:`read_detections` and the track2d
stage after them). Each bug the fuzzing found is pinned as an ``@example``.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from zf3d import track2d
from zf3d.camera import Camera, CameraGroup
from zf3d.errors import Zf3dError
from zf3d.io.anipose import read_anipose_toml, write_anipose_toml
from zf3d.io.calibration import DIST_LENGTHS, read_calibration, write_calibration
from zf3d.io.experiment import load_experiment
from zf3d.io.tables import read_detections, read_table
from zf3d.refraction import Interface

# Reproducible in CI: the same examples every run, no example database on disk.
FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def _parse(fn, path: Path):
    """``fn()``, or None after checking its Zf3dError is one line naming ``path``.

    Any other exception propagates: that is the failure the fuzzing looks for.
    """
    try:
        return fn()
    except Zf3dError as exc:
        msg = str(exc)
        assert "\n" not in msg and "\r" not in msg, f"multi-line message: {msg!r}"
        assert str(path) in msg, f"message does not name {path}: {msg!r}"
        return None


# -- value strategies -------------------------------------------------------------------------
NUMBERS = st.one_of(
    st.integers(-3, 12),
    st.integers(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 0.5, 1e-300, 1e300, 10**400, float("nan"), float("inf")]),
)
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=8))
JUNK = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=6) | st.integers(-2, 2), inner, max_size=3)
    ),
    max_leaves=10,
)


def _dump(d) -> bytes:
    # sort_keys=False: fuzzed mappings mix int and str keys, which do not sort
    return yaml.safe_dump(d, sort_keys=False, allow_unicode=True).encode()


def _truncated(texts: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    return st.tuples(texts, st.integers(0, 400)).map(lambda t: t[0][: t[1]])


def _finite(obj) -> bool:
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list):
        return all(_finite(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


# -- experiment.yaml --------------------------------------------------------------------------
VIEW_NAMES = st.sampled_from(["top", "front", "side", "a b", "", "../top"])
POSITIVE = st.floats(0.1, 1000) | st.integers(1, 240)
VEC3 = st.lists(st.floats(-500, 500), min_size=3, max_size=3)
BAD_VEC = st.lists(NUMBERS, max_size=4) | JUNK
PIXELS = st.lists(st.floats(0, 640), min_size=2, max_size=2)
# Per key of experiment.yaml: values the schema allows, and values it may not.
GOOD = {
    "fish": st.integers(1, 8),
    "fps": POSITIVE,
    "views": st.sampled_from([["top"], ["front"], ["top", "front"], ["front", "top"]]),
    "board": st.just({"name": "checkerboard_9x6_20mm"})
    | st.fixed_dictionaries(
        {"type": st.sampled_from(["checkerboard", "charuco"])},
        optional={
            "cols": st.integers(2, 12),
            "rows": st.integers(2, 12),
            "square_mm": POSITIVE,
            "marker_mm": POSITIVE,
            "dictionary": st.sampled_from(["DICT_4X4_50", "x"]),
        },
    ),
    "interfaces": st.dictionaries(
        st.sampled_from(["top", "front"]),
        st.fixed_dictionaries(
            {"point": VEC3, "normal": VEC3},
            optional={"n_inner": st.floats(1, 2), "glass_mm": st.floats(0, 10)},
        ),
        max_size=2,
    ),
    "world": st.fixed_dictionaries({"board_image": st.sampled_from(["0001", "a"])})
    | st.fixed_dictionaries(
        {
            "references": st.dictionaries(
                st.just("top"),
                st.fixed_dictionaries(
                    {
                        "pixels": st.lists(PIXELS, min_size=4, max_size=6),
                        "points_mm": st.lists(VEC3, min_size=4, max_size=6),
                    }
                ),
                min_size=1,
            )
        }
    ),
    "tank_mm": st.lists(POSITIVE, min_size=3, max_size=3),
    "notes": st.text(max_size=20),
}
BAD = {
    "fish": st.integers(-2, 0) | NUMBERS | JUNK,
    "fps": NUMBERS | JUNK,
    "views": st.lists(VIEW_NAMES, max_size=3) | JUNK,
    "board": st.fixed_dictionaries(
        {},
        optional={
            "name": st.sampled_from(["nope", "../boards/checkerboard_9x6_20mm", "a\0b"]) | JUNK,
            "type": st.sampled_from(["checkerboard", "circles"]) | JUNK,
            "cols": st.integers(-1, 3) | JUNK,
            "square_mm": NUMBERS,
        },
    )
    | JUNK,
    "interfaces": st.dictionaries(
        VIEW_NAMES | st.integers(0, 2),
        st.fixed_dictionaries(
            {"point": VEC3 | BAD_VEC, "normal": VEC3 | BAD_VEC},
            optional={"n_inner": NUMBERS, "glass_mm": NUMBERS, "n_glas": NUMBERS},
        )
        | JUNK,
        max_size=2,
    ),
    "world": st.fixed_dictionaries(
        {
            "references": st.dictionaries(
                VIEW_NAMES,
                st.fixed_dictionaries(
                    {"pixels": st.lists(st.lists(NUMBERS, max_size=3), max_size=5) | JUNK},
                    optional={"points_mm": st.lists(st.lists(NUMBERS, min_size=3, max_size=3))},
                ),
            )
        }
    )
    | st.fixed_dictionaries({"board_image": JUNK})
    | JUNK,
    "tank_mm": st.lists(NUMBERS, max_size=4) | JUNK,
    "notes": JUNK,
}


@st.composite
def experiment_docs(draw):
    """A valid experiment.yaml mapping with 0 to 3 keys deleted, spoilt or added."""
    doc = {"fish": draw(GOOD["fish"])}
    for key in draw(st.lists(st.sampled_from(sorted(GOOD)), unique=True)):
        doc[key] = draw(GOOD[key])
    for _ in range(draw(st.integers(0, 3))):
        key = draw(st.sampled_from(sorted(GOOD)))
        action = draw(st.sampled_from(["spoil", "spoil", "delete", "unknown"]))
        if action == "spoil":
            doc[key] = draw(BAD[key])
        elif action == "delete":
            doc.pop(key, None)
        else:
            doc[draw(st.text(max_size=6) | st.integers(-2, 2))] = draw(JUNK)
    return doc


DUMPED_DOCS = experiment_docs().map(_dump)
EXPERIMENT_FILES = st.one_of(
    DUMPED_DOCS,
    _truncated(DUMPED_DOCS),
    st.binary(max_size=80),
    st.text(max_size=80).map(str.encode),
)


@pytest.fixture(scope="module")
def exp_root(tmp_path_factory):
    """An experiment directory valid but for its experiment.yaml: a detections view and an
    image-folder view."""
    root = tmp_path_factory.mktemp("exp")
    (root / "detections").mkdir()
    (root / "detections" / "top.csv").write_text("frame,x,y\n0,10,12\n1,11,12\n")
    (root / "videos" / "front").mkdir(parents=True)
    cv2.imwrite(str(root / "videos" / "front" / "0000.png"), np.zeros((8, 8), np.uint8))
    return root


def _check_experiment(exp, root: Path) -> None:
    assert isinstance(exp.fish, int) and exp.fish >= 1
    assert exp.fps is None or (math.isfinite(exp.fps) and exp.fps > 0)
    assert exp.views and len(set(exp.views)) == len(exp.views)
    for v in exp.views:
        assert isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9_-]+", v)
        assert exp.video(v) is not None or exp.detections(v) is not None
    assert _finite(exp.config)
    if "board" in exp.config:
        board = _parse(exp.board, root)
        if board is not None:
            assert {"type", "cols", "rows", "square_mm"} <= set(board)


@settings(FUZZ, max_examples=250)
@given(data=EXPERIMENT_FILES)
@example(data=b"\xff\xfe fish: 2")  # was UnicodeDecodeError
@example(data=b"fish: 2\ninterfaces: {1: 5, top: 6}")  # was TypeError sorting the errors
@example(data=b"[" * 3000)  # was RecursionError
@example(data=b"fish: 2\nfps: .nan")  # was accepted: fps = nan
@example(data=b"fish: 2\nfps: .inf")  # was accepted: fps = inf
@example(data=b"fish: 2\nfps: 1" + b"0" * 400)  # was accepted; float(fps) overflows later
@example(data=b"fish: 2\ntank_mm: [.nan, 1, 1]")  # was accepted
@example(data=b"fish: 2\nboard: {name: ../../calib/boards/checkerboard_9x6_20mm}")  # path out
def test_experiment_yaml(exp_root, data):
    (exp_root / "experiment.yaml").write_bytes(data)
    exp = _parse(lambda: load_experiment(exp_root), exp_root)
    if exp is not None:
        _check_experiment(exp, exp_root)


# -- calibration.yaml / JSON / anipose TOML ---------------------------------------------------
def _group() -> CameraGroup:
    K = np.array([[900.0, 0, 322], [0, 900.0, 254], [0, 0, 1]])
    top = Camera("top", K, [-0.12, 0.05, 0.001, -0.001, 0.0], np.eye(3), np.zeros(3), (640, 512))
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    iface = Interface(point=[0, 0, 400], normal=[0, 0, 1])
    front = Camera("front", K, np.zeros(5), R, [10, -20, 500], (640, 512), iface)
    return CameraGroup([top, front])


_BASE = tempfile.TemporaryDirectory()
write_calibration(_group(), Path(_BASE.name) / "calibration.yaml", extra={"metadata": {"a": 1}})
write_anipose_toml(_group(), Path(_BASE.name) / "calibration.toml")
CALIB = yaml.safe_load((Path(_BASE.name) / "calibration.yaml").read_text())
TOML_TEXT = (Path(_BASE.name) / "calibration.toml").read_text()
_BASE.cleanup()

CAMERA_KEYS = ["K", "dist", "R", "t", "image_size", "interface", "rms_px"]
VALID = {  # other values a camera may have
    "K": st.builds(
        lambda f, c: [[f, 0, c], [0, f * 1.01, c], [0, 0, 1]], st.floats(1, 5e3), st.floats(0, 1e3)
    ),
    "dist": st.sampled_from(DIST_LENGTHS).flatmap(
        lambda n: st.lists(st.floats(-1, 1), min_size=n, max_size=n)
    ),
    "R": VEC3.map(lambda r: cv2.Rodrigues(np.radians(r))[0].tolist()),
    "t": VEC3,
    "image_size": st.lists(st.integers(0, 5000), min_size=2, max_size=2),
    "interface": st.fixed_dictionaries(
        {"point": st.just([0, 0, 400]), "normal": VEC3}, optional={"glass_mm": st.floats(0, 9)}
    ),
    "rms_px": NUMBERS | JUNK,
}
MATRIX_JUNK = st.sampled_from(
    [
        [[0, 0, 0], [0, 0, 0], [0, 0, 0]],  # singular
        [[1, 2, 3], [2, 4, 6], [0, 0, 1]],  # rank 2
        [[2, 0, 0], [0, 2, 0], [0, 0, 2]],  # scaled
        [[1, 0, 0], [0, 1, 0], [0, 0, -1]],  # reflection
        [[-900, 0, 322], [0, 900, 254], [0, 0, 1]],
        [[1, 2], [3, 4]],
        [[1, 2, 3], [4, 5]],
        list(range(9)),
        list(range(3)),
        "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]",
    ]
)


@st.composite
def calibration_dicts(draw):
    """A valid calibration with a few fields deleted, reshaped, NaN'd or replaced."""
    d = json.loads(json.dumps(CALIB))
    for _ in range(draw(st.integers(0, 4))):
        where = draw(st.sampled_from(["top", "front", "(top level)"]))
        if where == "(top level)":
            key = draw(st.sampled_from(["version", "cameras", "world", "metadata", "units"]))
            if draw(st.booleans()):
                d.pop(key, None)
            else:
                d[key] = draw(JUNK)
            continue
        cams = d.get("cameras")
        if not isinstance(cams, dict) or not isinstance(cams.get(where), dict):
            continue
        cam = cams[where]
        key = draw(st.sampled_from(CAMERA_KEYS))
        action = draw(
            st.sampled_from(["valid", "delete", "junk", "matrix", "nan", "shape", "string"])
        )
        if action == "valid":
            cam[key] = draw(VALID[key])
        elif action == "delete":
            cam.pop(key, None)
        elif action == "junk":
            cam[key] = draw(JUNK)
        elif action == "matrix":
            cam[key] = draw(MATRIX_JUNK)
        elif action == "nan" and isinstance(cam.get(key), list) and cam[key]:
            flat = cam[key] if not isinstance(cam[key][0], list) else cam[key][0]
            flat[draw(st.integers(0, len(flat) - 1))] = draw(
                st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e308, 10**400])
            )
        elif action == "shape":
            cam[key] = draw(st.lists(NUMBERS, max_size=15))
        elif action == "string":
            cam[key] = str(cam.get(key))
    if isinstance(d.get("cameras"), dict) and draw(st.booleans()):  # a non-text camera name
        d["cameras"][draw(st.sampled_from([5, None, True]))] = CALIB["cameras"]["top"]
    return d


def _json(d) -> bytes:
    return json.dumps(d, default=str).encode()  # NaN, Infinity: JSON that YAML reads as text


CALIBRATION_FILES = st.one_of(
    calibration_dicts().map(_dump),
    calibration_dicts().map(_json),
    _truncated(st.just(_dump(CALIB))),
    st.binary(max_size=80),
    st.text(max_size=80).map(str.encode),
)


def _check_group(group: CameraGroup) -> None:
    assert group.cameras and len(set(group.names)) == len(group.names)
    assert all(isinstance(n, str) and n for n in group.names)
    assert isinstance(group.metadata, dict) and isinstance(group.world, str)
    for cam in group.cameras:
        K = cam.K
        assert np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
        np.testing.assert_allclose(K[2], [0, 0, 1], atol=1e-9)
        assert cam.dist.size in DIST_LENGTHS and np.isfinite(cam.dist).all()
        assert np.isfinite(cam.R).all() and np.isfinite(cam.t).all() and cam.t.shape == (3,)
        np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-3)
        assert np.linalg.det(cam.R) > 0
        assert len(cam.image_size) == 2 and min(cam.image_size) >= 0
        if cam.interface is not None:
            i = cam.interface
            assert np.isfinite([*i.point, *i.normal, i.n_outer, i.n_inner, i.glass_mm]).all()
        # the cameras must be usable, not just stored: OpenCV takes their K and dist
        cam.pinhole().project(np.array([[1.0, 2.0, 600.0]]))
        cam.undistort(np.array([[100.0, 120.0]]))


@settings(FUZZ, max_examples=250)
@given(data=CALIBRATION_FILES)
@example(data=_dump({**CALIB, "cameras": {"top": {**CALIB["cameras"]["top"], "image_size": [1]}}}))
@example(data=b"version: 1\ncameras:\n  top: {K: [[1,0,0],[0,1,0],[0,0,1]], image_size: [.inf, 1]}")
@example(data=b"\xff\xfeversion: 1")  # was UnicodeDecodeError
@example(data=_dump({**CALIB, "cameras": {"top": {**CALIB["cameras"]["top"], "dist": [1, 2]}}}))
@example(data=_dump({**CALIB, "metadata": [1, 2]}))  # was accepted, breaks {**metadata}
def test_calibration_yaml(data):
    _camera_file(data, "calibration.yaml", read_calibration)


def _camera_file(data: bytes, name: str, reader) -> None:
    """Write ``data`` as ``name``, read it with ``reader``: a valid group or a clean error."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_bytes(data)
        group = _parse(lambda: reader(path), path)
        if group is not None:
            _check_group(group)


TOML_VALUES = st.sampled_from(
    [
        "nan",
        "inf",
        "-inf",
        '"abc"',
        "[]",
        "[ 1, 2,]",
        "[ [ 1, 2,], [ 3,],]",
        "[ [ 0, 0, 0,], [ 0, 0, 0,], [ 0, 0, 1,],]",
        "[ [ 1, 0, 0,], [ 0, 1, 0,], [ 0, 0, 0,],]",
        "[ nan, 0, 0,]",
        "[ inf, 1024,]",
        "[ 1e308, 1e308, 1e308,]",
        "{ a = 1 }",
        "true",
        "1979-05-27",
        "[ 1024,]",
        "5",
        "[" * 2000,
    ]
)


@st.composite
def toml_texts(draw):
    """The anipose file of :func:`_group` with lines deleted, values replaced, or cut."""
    lines = TOML_TEXT.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["delete", "value", "text", "fisheye", "table"]))
        if action == "delete":
            del lines[i]
        elif action == "value" and " = " in lines[i]:
            lines[i] = lines[i].split(" = ")[0] + " = " + draw(TOML_VALUES | st.text(max_size=10))
        elif action == "text":
            lines.insert(i, draw(st.text(max_size=30)))
        elif action == "fisheye":
            lines.insert(i, "fisheye = " + draw(st.sampled_from(["true", "false", '"no"'])))
        elif action == "table":
            lines.insert(i, draw(st.sampled_from(["cam_0 = 5", "metadata = 3", "[cam_7]"])))
        if not lines:
            break
    text = "\n".join(lines) + "\n"
    return text[: draw(st.integers(0, len(text)))] if draw(st.booleans()) else text


@settings(FUZZ, max_examples=250)
@given(data=st.one_of(toml_texts().map(str.encode), st.binary(max_size=60)))
@example(data=b"cam_0 = 5\n")  # was AttributeError
@example(data=TOML_TEXT.replace("640, 512", "inf, 512", 1).encode())  # was OverflowError
@example(data=TOML_TEXT.replace("640, 512", "512", 1).encode())  # was IndexError
@example(data=b"\xff[cam_0]")  # was UnicodeDecodeError
@example(data=b"a = " + b"[" * 3000)  # was RecursionError
@example(data=("metadata = 5\n" + TOML_TEXT.replace("[metadata]", "")).encode())  # TypeError
def test_anipose_toml(data):
    _camera_file(data, "calibration.toml", read_anipose_toml)


# -- detections/<view>.csv --------------------------------------------------------------------
COLUMNS = ["frame", "x", "y", "major", "minor", "angle", "occluded", "likelihood"]
FRAMES = st.integers(0, 12).map(str)
COORDS = st.floats(0, 40).map(repr) | st.integers(0, 40).map(str)
BAD_CELLS = st.one_of(
    st.integers(-3, 60).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "nan", "NaN", "inf", "-inf", "abc", " 3", "1e3", "2.0", "0x10", "True"]),
    st.sampled_from(['"1,2"', '"a""b"', '"line\nbreak"', "#", "1e400", "-0.6", "63.6"]),
    st.text(max_size=4),
)


@st.composite
def detection_files(draw):
    """A CSV table: a subset of the columns, ragged rows of fuzzed cells, comment lines."""
    cols = draw(st.lists(st.sampled_from(COLUMNS), unique=True, max_size=6))
    if draw(st.integers(0, 3)):  # mostly with frame, x, y, so the values get checked
        cols = ["frame", "x", "y"] + [c for c in cols if c not in ("frame", "x", "y")]
    lines = [",".join(cols)] if draw(st.integers(0, 5)) else []
    bad_percent = draw(st.sampled_from([0, 5, 30, 100]))
    for _ in range(draw(st.integers(0, 6))):
        # a ragged row now and then: a value too many or too few
        n = len(cols) + (draw(st.sampled_from([-1, 1])) if draw(st.integers(0, 19)) == 0 else 0)
        cells = [
            draw(BAD_CELLS if draw(st.integers(0, 99)) < bad_percent else good)
            for good in [FRAMES if c == "frame" else COORDS for c in cols + ["x"]][: max(n, 0)]
        ]
        if draw(st.integers(0, 9)) == 0:
            lines.append("# a comment")
        lines.append(",".join(cells) + ("," if draw(st.integers(0, 9)) == 0 else ""))
    if draw(st.booleans()):  # duplicate a row
        lines.append(lines[-1] if lines else "")
    return "\n".join(lines).encode() + (b"\n" if draw(st.booleans()) else b"")


DETECTION_FILES = st.one_of(detection_files(), detection_files(), st.binary(max_size=40))
IMAGE_SIZES = st.none() | st.tuples(st.integers(1, 64), st.integers(1, 64))


def _check_detections(det: pd.DataFrame, image_size) -> None:
    assert len(det) > 0 and det["frame"].dtype == np.int64 and (det["frame"] >= 0).all()
    x, y = det["x"].to_numpy(), det["y"].to_numpy()
    assert x.dtype == np.float64 and y.dtype == np.float64
    assert np.isfinite(x).all() and np.isfinite(y).all() and (x >= -0.5).all() and (y >= -0.5).all()
    if image_size is not None:
        assert (x <= image_size[0] - 0.5).all() and (y <= image_size[1] - 0.5).all()
    for c in ("major", "minor", "angle", "occluded"):
        if c in det:
            v = det[c].to_numpy()
            assert v.dtype == np.float64 and not np.isinf(v).any()
    # what the multi-view track2d stage does with them
    cand = track2d.unlinked_detections(det)
    assert len(cand) == len(det) and (cand["id"] == -1).all()


@settings(FUZZ, max_examples=400)
@given(data=DETECTION_FILES, image_size=IMAGE_SIZES)
@example(data=b"frame,x,y\n0,nan,1\n", image_size=None)  # was ValueError (NaN to int)
@example(data=b"frame,x,y\nnan,1,1\n", image_size=None)  # was ValueError
@example(data=b"frame,x,y\na,1,1\n", image_size=None)  # was ValueError
@example(data=b"frame,x,y\n0,a,1\n", image_size=None)  # was ValueError
@example(data=b"frame,x,y\n0,inf,1\n", image_size=None)  # was OverflowError
@example(data=b"frame,x,y\n0,-50,1\n", image_size=None)  # was ValueError (negative shape)
@example(data=b"frame,x,y\n0,1,2,\n", image_size=None)  # was read shifted: frame 1, x 2
@example(data=b"frame,x,y\n0,1,1,1\n", image_size=None)  # was read shifted
@example(data=b"frame,x,y,major,minor,angle\n0,1,1,a,1,1\n", image_size=None)
@example(data=b"frame,x,y\n0,100,1\n", image_size=(64, 48))  # off the image
@example(data=b"frame,x,y\n", image_size=None)  # header only
def test_detections_csv(data, image_size):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "detections" / "top.csv"
        path.parent.mkdir()
        path.write_bytes(data)
        table = _parse(lambda: read_table(path, ["frame", "x", "y"]), path)
        if table is not None:
            assert {"frame", "x", "y"} <= set(table.columns)
            assert table["frame"].dtype == np.int64 and (table["frame"] >= 0).all()
        det = _parse(lambda: read_detections(path, image_size), path)
        if det is not None:
            _check_detections(det, image_size)


@st.composite
def small_detection_files(draw):
    """Few frames and small coordinates, so the particle filter runs in milliseconds."""
    cols = ["frame", "x", "y"] + draw(st.sampled_from([[], ["major", "minor", "angle"]]))
    bad = st.sampled_from(["", "nan", "inf", "x", "1.5", "-1", "-0.6", "70"])
    good = {"frame": st.integers(0, 6).map(str)}
    rows = []
    for _ in range(draw(st.integers(0, 10))):
        cells = [
            draw(bad if draw(st.integers(0, 19)) == 0 else good.get(c, st.floats(0, 40).map(repr)))
            for c in cols
        ]
        rows.append(",".join(cells))
    return "\n".join([",".join(cols), *rows]).encode() + b"\n"


@settings(FUZZ, max_examples=40)
@given(
    data=small_detection_files(),
    fish=st.integers(1, 3),
    image_size=st.none() | st.just((64, 48)),
)
def test_detections_single_view_tracking(data, fish, image_size):
    """The single-view track2d stage on whatever read_detections accepts: a track table or
    a Zf3dError (the tracker's own, which need not name the file), nothing else."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "top.csv"
        path.write_bytes(data)
        det = _parse(lambda: read_detections(path, image_size), path)
        if det is None:
            return
        try:
            tracks = track2d.track_detections(det, fish, {})
        except Zf3dError as exc:
            assert "\n" not in str(exc)
            return
        assert {"frame", "id", "x", "y"} <= set(tracks.columns)


# -- the messages themselves ------------------------------------------------------------------
@pytest.mark.parametrize(
    ("text", "image_size", "message"),
    [
        (
            "frame,x,y\n0,1,2\n1,nan,2\n",
            None,
            r"top\.csv: row 2: x is empty or NaN; remove the row",
        ),
        ("frame,x,y\n0,1,2\n1,,2\n", None, r"row 2: x is empty or NaN"),
        ("frame,x,y\n0,1,inf\n", None, r"row 1: y is inf"),
        ("frame,x,y\n0,abc,2\n", None, r"row 1: x is 'abc', not a number"),
        ("# made by hand\nframe,x,y\n0,1,2\n-3,1,2\n", None, r"row 2: frame is negative \(-3\)"),
        ("frame,x,y\n2.5,1,2\n", None, r"row 1: frame is not a whole number \(2\.5\)"),
        ("frame,x,y\n0,-4,2\n", None, r"row 1: x = -4 px is off the image"),
        ("frame,x,y\n0,1,2\n0,64,2\n", (64, 48), r"row 2: x = 64 px is off the 64 x 48 px image"),
        ("frame,x,y\n0,1,48\n", (64, 48), r"row 1: y = 48 px is off the 64 x 48 px image"),
        ("frame,x,y,major\n0,1,2,-1\n", None, r"row 1: major = -1 must be >= 0"),
        ("frame,x,y\n0,1,2,3\n", None, r"more values than the header has columns \(frame,x,y\)"),
        ("frame,x,y\n", None, r"no detections \(only a header\)"),
        ("frame,y\n0,1\n", None, r"missing column\(s\) x"),
    ],
)
def test_detection_messages(tmp_path, text, image_size, message):
    path = tmp_path / "top.csv"
    path.write_text(text)
    with pytest.raises(Zf3dError, match=message):
        read_detections(path, image_size)


def test_detections_read_as_typed(tmp_path):
    path = tmp_path / "top.csv"
    # spaces after commas, integral float frames, a trailing comma, empty optional values
    path.write_text("frame, x, y, major, occluded\n0, 1.5, 2, , 1,\n3.0, 63.5, 47.5, 4, ,\n")
    det = read_detections(path, (64, 48))
    assert det["frame"].tolist() == [0, 3] and det["frame"].dtype == np.int64
    assert det["x"].tolist() == [1.5, 63.5] and det["y"].tolist() == [2.0, 47.5]
    assert np.isnan(det["major"][0]) and det["occluded"].tolist() == [1.0, 0.0]


def test_experiment_image_size(tmp_path):
    (tmp_path / "detections").mkdir()
    (tmp_path / "detections" / "top.csv").write_text("frame,x,y\n0,1,2\n")
    (tmp_path / "experiment.yaml").write_text("fish: 1\n")
    exp = load_experiment(tmp_path)
    assert exp.image_size("top") is None  # experiment.yaml alone does not know it
    (tmp_path / "calib" / "top").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "calib" / "top" / "01.png"), np.zeros((30, 40), np.uint8))
    assert exp.image_size("top") == (40, 30)  # the board images'
    write_calibration(_group(), tmp_path / "calibration.yaml")
    assert exp.image_size("top") == (640, 512)  # a given calibration comes first
    assert exp.image_size("side") is None


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("fish: 2\nfps: .nan\n", r"experiment\.yaml: fps: nan is not a finite number"),
        ("fish: 2\ninterfaces: {top: {point: [0, 0, .inf], normal: [0, 0, 1]}}\n",
         r"interfaces/top/point/2: inf is not a finite number"),
        ("fish: 2\nboard: {name: ../x}\n", r"board/name: '\.\./x' does not match"),
    ],
)  # fmt: skip
def test_experiment_messages(exp_root, text, message):
    (exp_root / "experiment.yaml").write_text(text)
    with pytest.raises(Zf3dError, match=message):
        load_experiment(exp_root)


@pytest.mark.parametrize(
    ("camera", "message"),
    [
        ({"K": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}, r"camera top: K has focal lengths fx = 0"),
        ({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}, r"K must be \[\[fx, 0, cx\]"),
        ({"dist": [0.1, 0.2, 0.3]}, r"dist must be a list of 0, 4, 5, 8, 12 or 14 numbers"),
        ({"R": [[2, 0, 0], [0, 2, 0], [0, 0, 2]]}, r"R is not a rotation matrix"),
        ({"t": [0, 0]}, r"t must be \[tx, ty, tz\]"),
        ({"image_size": [640]}, r"image_size must be \[width, height\]"),
        ({"interface": {"point": [0, 0, float("nan")], "normal": [0, 0, 1]}}, "interface point"),
    ],
)
def test_calibration_messages(tmp_path, camera, message):
    d = json.loads(json.dumps(CALIB))
    d["cameras"]["top"].update(camera)
    path = tmp_path / "calibration.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(Zf3dError, match=re.escape(str(path)) + ".*" + message):
        read_calibration(path)

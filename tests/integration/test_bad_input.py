"""Bad input: one clear line, a non-zero exit, no partial outputs; the other experiments run.

Each case copies a small synthetic experiment, breaks one thing and runs the stage of the
workflow that meets it first, as the workflow would (``zf3d STAGE EXP --out OUT``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from workflow_helpers import REPO, venv_env

from zf3d.synth import make_experiment

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bad_bases")
    size = (480, 384)
    return {
        "mono": make_experiment(
            tmp / "mono", fish=3, frames=60, mono=True, seed=4, image_size=size, n_boards=6
        ),
        "stereo": make_experiment(
            tmp / "stereo", fish=3, frames=60, seed=3, image_size=size, n_boards=8
        ),
    }


# -- how to break an experiment -------------------------------------------------------------
def _frames(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


def _write(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> None:
    h, w = frames[0].shape[:2]
    tmp = path.with_name("tmp_" + path.name)
    out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        out.write(f)
    out.release()
    tmp.replace(path)


def _yaml(exp: Path, old: str, new: str) -> None:
    p = exp / "experiment.yaml"
    text = p.read_text()
    assert old in text, (old, text)  # the fixture's file, not user input
    p.write_text(text.replace(old, new))


def truncated(exp):
    v = exp / "videos" / "top.mp4"
    v.write_bytes(v.read_bytes()[:20000])


def truncated_avi(exp):
    # an AVI cut short still opens, its header listing all 60 frames; 36 decode
    mp4 = exp / "videos" / "top.mp4"
    avi = exp / "videos" / "top.avi"
    frames = _frames(mp4)
    out = cv2.VideoWriter(str(avi), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (480, 384))
    for f in frames:
        out.write(f)
    out.release()
    mp4.unlink()
    avi.write_bytes(avi.read_bytes()[: int(0.6 * avi.stat().st_size)])


def zero_byte(exp):
    (exp / "videos" / "top.mp4").write_bytes(b"")


def not_a_video(exp):
    (exp / "videos" / "top.mp4").write_text("frame,x,y\n0,1,2\n")


def fewer_frames(exp):
    v = exp / "videos" / "front.mp4"
    _write(v, _frames(v)[:50])


def other_fps(exp):
    v = exp / "videos" / "front.mp4"
    _write(v, _frames(v), fps=25.0)
    _yaml(exp, "fps: 30.0\n", "")


def dotted_view_name(exp):
    (exp / "videos" / "top.mp4").rename(exp / "videos" / "top.v2.mp4")
    _yaml(exp, "views:\n- top\n", "")  # the views named by the files


def broken_link(exp):
    # a link to a recording on a drive that is not mounted
    (exp / "videos" / "top.mp4").unlink()
    (exp / "videos" / "top.mp4").symlink_to(exp / "elsewhere" / "top.mp4")


def no_calibration(exp):
    shutil.rmtree(exp / "calib")


def too_few_boards(exp):
    for view in ("top", "front"):
        for f in sorted((exp / "calib" / view).iterdir())[2:]:
            f.unlink()


def unknown_key(exp):
    _yaml(exp, "fish: 3\n", "fish: 3\nfsh: 3\n")


def wrong_type(exp):
    _yaml(exp, "fish: 3\n", "fish: three\n")


def negative_fish(exp):
    _yaml(exp, "fish: 3\n", "fish: -2\n")


def more_fish_than_declared(exp):
    _yaml(exp, "fish: 3\n", "fish: 1\n")


def all_black(exp):
    v = exp / "videos" / "top.mp4"
    _write(v, [np.zeros_like(f) for f in _frames(v)])


def _detections(exp, value: str):
    shutil.rmtree(exp / "videos")
    (exp / "detections").mkdir()
    rows = ["frame,x,y"] + [f"{t},{100 + t},{200}" for t in range(30)]
    rows[10] = f"9,{value},200"
    (exp / "detections" / "top.csv").write_text("\n".join(rows) + "\n")
    _yaml(exp, "fish: 3\n", "fish: 1\n")


def nan_detection(exp):
    _detections(exp, "nan")


def detection_outside_image(exp):
    _detections(exp, "5000")


# case -> (base experiment, how to break it, the stage that meets it, what the line names)
CASES: dict[str, tuple[str, Callable, str, list[str]]] = {
    "truncated video": ("mono", truncated, "track2d", ["videos/top.mp4", "re-encode"]),
    "truncated AVI": ("mono", truncated_avi, "track2d", ["videos/top.avi", "of the 60 frames"]),
    "truncated AVI at check": (
        "mono", truncated_avi, "check", ["videos/top.avi", "frame 57 of the 60 frames"]
    ),
    "zero-byte video": ("mono", zero_byte, "track2d", ["videos/top.mp4", "0 bytes"]),
    "not a video": ("mono", not_a_video, "track2d", ["videos/top.mp4", "not a video"]),
    "views of different length": (
        "stereo", fewer_frames, "track2d", ["videos", "top.mp4: 60", "front.mp4: 50"]
    ),
    "views at different frame rates": (
        "stereo", other_fps, "track2d", ["videos", "30", "25", "frame rate"]
    ),
    "stereo without calibration": (
        "stereo", no_calibration, "check", ["calib", "top, front", "calibration.yaml"]
    ),
    "board in too few images": (
        "stereo", too_few_boards, "calibrate", ["calib/top", "add board images"]
    ),
    "unknown key": ("mono", unknown_key, "calibrate", ["experiment.yaml", "'fsh'", "allowed"]),
    "wrong type": (
        "mono", wrong_type, "calibrate", ["experiment.yaml", "fish", "integer", "number of fish"]
    ),
    "negative fish count": (
        "mono", negative_fish, "calibrate",
        ["experiment.yaml", "-2", "set fish to an integer from 1"],
    ),
    "more fish than declared": (
        "mono", more_fish_than_declared, "track2d", ["videos/top.mp4", "fish: 1", "set fish: 3"]
    ),
    "all-black video": ("mono", all_black, "track2d", ["videos/top.mp4", "blank"]),
    "a dot in a view name": (
        "mono", dotted_view_name, "check", ["videos/top.v2.mp4", "'top.v2'", "top_v2.mp4"]
    ),
    "broken symbolic link": (
        "mono", broken_link, "check", ["videos/top.mp4", "elsewhere/top.mp4", "does not exist"]
    ),
    "NaN in detections": ("mono", nan_detection, "track2d", ["detections/top.csv", "NaN"]),
    "detection outside the image": (
        "mono", detection_outside_image, "track2d", ["detections/top.csv", "5000"]
    ),
}  # fmt: skip

STAGE_OUTPUTS = {
    "check": ["check.yaml"],
    "track2d": ["tracks2d/top.csv", "tracks2d/front.csv"],
    "calibrate": ["calibration.yaml", "calibration_qc.png"],
}


def _stage(stage: str, exp: Path, out: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "zf3d", stage, str(exp), "--out", str(out)]
    if stage == "check":  # the workflow's job for an experiment that cannot run
        cmd[-1] = str(out / "check.yaml")
    if stage == "track2d":
        cmd += ["--view", "top"]
    return subprocess.run(cmd, env=venv_env(), capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_gives_one_line_and_no_outputs(case, bases, tmp_path):
    base, breaker, stage, needles = CASES[case]
    exp = tmp_path / "exp"
    shutil.copytree(bases[base], exp)
    breaker(exp)
    out = tmp_path / "out"
    proc = _stage(stage, exp, out)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"zf3d {stage}: error: "), proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    for needle in needles:
        assert needle in last, (needle, last)
    # no output of the stage, and no temporary file left behind
    left = [p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()]
    assert not [f for f in left if f in STAGE_OUTPUTS[stage] or Path(f).name.startswith(".")], left


def test_a_few_black_frames_are_tracked_through(bases, tmp_path):
    """Dropped (black) frames inside a good video are not an error: the fish coast."""
    exp = tmp_path / "exp"
    shutil.copytree(bases["mono"], exp)
    v = exp / "videos" / "top.mp4"
    frames = _frames(v)
    _write(v, [np.zeros_like(f) if 20 <= t < 25 else f for t, f in enumerate(frames)])
    proc = _stage("track2d", exp, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr[-2000:]
    tracks = pd.read_csv(tmp_path / "out" / "tracks2d" / "top.csv", comment="#")
    assert sorted(tracks["frame"].unique()) == list(range(60))
    assert tracks.loc[tracks["frame"].between(20, 24), "coasting"].all()
    assert not tracks.loc[tracks["frame"] >= 30, "coasting"].all()


def test_keep_going_finishes_the_other_experiments(bases, tmp_path):
    """A run over good and bad experiments: the good one completes, each bad one fails alone."""
    root = tmp_path / "exps"
    root.mkdir()
    shutil.copytree(bases["mono"], root / "good")
    bad = ("unknown key", "stereo without calibration", "all-black video", "truncated video",
           "a dot in a view name")  # fmt: skip
    for name in bad:
        base, breaker, *_ = CASES[name]
        exp = root / name.replace(" ", "_")
        shutil.copytree(bases[base], exp)
        breaker(exp)
    results = tmp_path / "results"
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
           "--cores", "2", "--keep-going", "--directory", str(tmp_path),
           "--config", f"experiments={root}", f"results={results}"]  # fmt: skip
    proc = subprocess.run(cmd, env=venv_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode != 0
    assert (results / "good" / "report.html").is_file(), proc.stderr[-3000:]
    assert (results / "good" / "tracks2d" / "top.csv").is_file()
    for name, needle in [
        ("unknown_key", "'fsh' was unexpected"),
        ("stereo_without_calibration", "no board images for view(s) top, front"),
        ("all-black_video", "blank video"),
        ("truncated_video", "re-encode it"),
        ("a_dot_in_a_view_name", "may only hold letters, digits"),
    ]:
        out = results / name
        assert not (out / "report.html").exists() and not (out / "tracks2d" / "top.csv").exists()
        logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
        assert needle in logs, (name, logs[-1000:])


def test_frame_offset_aligns_a_view_that_started_early(bases, tmp_path):
    """``frame_offset: {front: 7}``: the front camera started 7 frames early. Its tracks
    over the shared frames equal those of the aligned recording, byte for byte (lossless
    image folders, so the only difference is the 7 extra frames)."""

    def as_folder(exp: Path, view: str, lead: int) -> None:
        video = exp / "videos" / f"{view}.mp4"
        frames = _frames(video)
        video.unlink()
        folder = exp / "videos" / view
        folder.mkdir()
        rng = np.random.default_rng(0)
        extra = [rng.integers(0, 255, frames[0].shape, dtype=np.uint8) for _ in range(lead)]
        for i, f in enumerate(extra + frames):
            cv2.imwrite(str(folder / f"{i:05d}.png"), f)

    aligned, shifted = tmp_path / "aligned", tmp_path / "shifted"
    for exp, lead in ((aligned, 0), (shifted, 7)):
        shutil.copytree(bases["stereo"], exp)
        as_folder(exp, "top", 0)
        as_folder(exp, "front", lead)
    proc = _stage("track2d", shifted, tmp_path / "out_no_offset")
    assert proc.returncode == 2 and "frame_offset: {front: 12}" in proc.stderr, proc.stderr
    _yaml(shifted, "fish: 3\n", "fish: 3\nframe_offset: {front: 7}\n")
    for exp in (aligned, shifted):
        for view in ("top", "front"):
            cmd = [sys.executable, "-m", "zf3d", "track2d", str(exp), "--view", view,
                   "--out", str(tmp_path / f"out_{exp.name}")]  # fmt: skip
            run = subprocess.run(cmd, env=venv_env(), capture_output=True, text=True)
            assert run.returncode == 0, run.stderr[-2000:]
    for view in ("top", "front"):
        a = (tmp_path / "out_aligned" / "tracks2d" / f"{view}.csv").read_bytes()
        b = (tmp_path / "out_shifted" / "tracks2d" / f"{view}.csv").read_bytes()
        assert a == b, view

"""Tests of zf3d.report: the self-contained HTML report, and its rendering in Chromium."""

import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from zf3d.report import build_report


def _tracks(n_fish=3, n_frames=120, seed=0):
    """Fish swimming on circles, two of them merged in frames 50-59."""
    rng = np.random.default_rng(seed)
    rows = []
    for f in range(n_frames):
        for i in range(n_fish):
            th = 0.05 * f + 2 * np.pi * i / n_fish
            x, y = 200 + 80 * np.cos(th) + rng.normal(0, 0.3), 150 + 80 * np.sin(th)
            merged = 50 <= f < 60 and i < 2
            ang = np.degrees(th) + 90
            rows.append((f, i, x, y, 20.0, 5.0, ang, 2 if merged else 1, False))
    cols = ["frame", "id", "x", "y", "major", "minor", "angle", "n_in_blob", "coasting"]
    return pd.DataFrame(rows, columns=cols)


def _report():
    t2 = _tracks()
    t3 = t2[["frame", "id", "x", "y"]].assign(z=500.0 + t2["frame"] * 0.1)
    calib = {"cameras": {"top": {"rms_px": 0.1, "stereo_rms_px": 0.12, "n_images": 20}}}
    ev = {"3d": {"mota": 0.9, "idf1": 0.95, "num_switches": 1, "threshold": 10.0}}
    summary = pd.DataFrame({"id": [0, 1, 2], "frames": [120] * 3})
    return build_report(
        "exp1", 3, {"top": t2}, t3, summary, calib, None, ev, fps=30.0, method3d="track3d"
    )


def test_report_is_self_contained_with_every_section():
    text = _report()
    assert text.startswith("<!DOCTYPE html>")
    for section in [
        "Summary",
        "Evaluation against the ground truth",
        "Calibration",
        "Observations per frame",
        "Crossings and identity decisions",
        "Trajectories",
        "Motion: speed and turning",
    ]:
        assert f"<h2>{section}</h2>" in text, section
    srcs = re.findall(r'src="([^"]*)"', text)
    assert len(srcs) >= 5 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert "http://" not in text and "https://" not in text  # nothing fetched
    assert "top: 2 decisions" in text  # the two fish leaving the merge
    assert "stereo (3D, fuse3d method track3d)" in text  # which 3D stage made the tracks
    assert "<td>10 mm</td>" in text  # the evaluation threshold with its unit


def test_report_without_3d_calibration_or_crossings():
    t2 = _tracks(n_fish=2).assign(n_in_blob=1)
    text = build_report("mono", 2, {"top": t2})
    assert "monocular (2D)" in text and "No crossings" in text and "No calibration" in text
    assert "Evaluation against the ground truth" not in text
    # a single calibrated camera: its table has no empty stereo column
    mono = {"cameras": {"top": {"rms_px": 0.2, "stereo_rms_px": None, "n_images": 12}}}
    text = build_report("mono", 2, {"top": t2}, calibration=mono)
    assert "rms_px" in text and "stereo_rms_px" not in text


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not installed")
def test_report_renders_in_headless_chromium(tmp_path):
    path = tmp_path / "report.html"
    path.write_text(_report(), encoding="utf-8")
    proc = subprocess.run(
        [
            "chromium",
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--virtual-time-budget=10000",
            "--dump-dom",
            path.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    body = re.search(r"<body[^>]*>", proc.stdout)
    assert body, proc.stderr[-2000:]
    # the page's script counts the figures the browser decoded
    n = re.search(r'data-figures="(\d+)"', body.group(0))
    loaded = re.search(r'data-figures-loaded="(\d+)"', body.group(0))
    assert n and loaded, body.group(0)
    assert int(n.group(1)) >= 5 and loaded.group(1) == n.group(1)


def test_runtime_line():
    from zf3d.report import report_runtimes

    assert report_runtimes({}) == ""
    line = report_runtimes({"track2d_top": 12.04, "fuse3d": 3.0})
    assert "Runtime: 15 s in all" in line and "track2d_top 12.0 s" in line

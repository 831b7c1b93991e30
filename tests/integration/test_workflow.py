"""End to end: `zf3d synth` experiments through the Snakemake workflow."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from workflow_helpers import run_snakemake, venv_env

from zf3d.synth import make_experiment

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]


def _env():
    return venv_env()


def _snakemake(workdir, exp, results, *extra):
    return run_snakemake(workdir, exp, results, *extra)


def _job_stats(text: str) -> dict[str, int]:
    """Parse snakemake's 'Job stats' table: job name -> count."""
    jobs = {}
    lines = text.split("Job stats:")[-1].splitlines()
    for line in lines[3:]:
        parts = line.split()
        if len(parts) != 2 or not parts[1].isdigit():
            break
        jobs[parts[0]] = int(parts[1])
    return jobs


@pytest.fixture(scope="module")
def stereo_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stereo")
    exp = make_experiment(
        tmp / "exp3", fish=3, frames=120, seed=3, image_size=(480, 384), n_boards=10
    )
    _snakemake(tmp, exp, tmp / "results")
    return exp, tmp / "results" / "exp3"


def test_stereo_output_contract(stereo_run):
    exp, out = stereo_run
    for f in [
        "calibration.yaml",
        "calibration_qc.png",
        "tracks2d/top.csv",
        "tracks2d/front.csv",
        "tracks3d.csv",
        "tracks3d.meta.yaml",
        "summary.csv",
        "trajectories.png",
        "evaluation.json",
        "logs/calibrate.log",
        "logs/track2d_top.log",
        "logs/fuse3d.log",
        "logs/export_summary.log",
        "logs/export_tracks3d.log",
        "tracks3d.parquet",
        "tracks3d.kinematics.csv",
        "tracks3d.nc",
        "tracks2d/top.parquet",
        "tracks2d/front.nc",
        "report.html",
        "logs/report.log",
        "tracks3d.ply",
        "tracks2d_3d/top.csv",
        "tracks2d_3d/front.csv",
    ]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    t3 = pd.read_csv(out / "tracks3d.csv")
    assert list(t3.columns[:5]) == ["frame", "id", "x", "y", "z"]
    assert sorted(t3["id"].unique()) == [0, 1, 2]
    t2 = pd.read_csv(out / "tracks2d" / "top.csv")
    assert list(t2.columns[:7]) == ["frame", "id", "x", "y", "major", "minor", "angle"]
    assert t2.groupby("frame")["id"].nunique().max() == 3


def test_stereo_accuracy(stereo_run):
    _, out = stereo_run
    m = json.loads((out / "evaluation.json").read_text())["3d"]
    assert m["mota"] >= 0.85, m
    assert m["motp"] < 3.0, m  # mm


def test_rerun_is_a_no_op_and_param_change_reruns_only_dependents(stereo_run, tmp_path):
    exp, out = stereo_run
    results = out.parent
    cwd = results.parent
    dry = _snakemake(cwd, exp, results, "-n")
    assert "Nothing to be done" in dry.stdout + dry.stderr
    override = tmp_path / "override.yaml"
    override.write_text("fuse3d:\n  gate_mm: 9.0\n")
    dry = _snakemake(cwd, exp, results, "-n", "--configfile", str(override))
    jobs = _job_stats(dry.stdout + dry.stderr)
    assert jobs.get("fuse3d") == 1 and "track2d" not in jobs and "calibrate" not in jobs, jobs
    # experiment.yaml: an edited note reruns nothing, a changed setting the stages reading it
    yml = exp / "experiment.yaml"
    before = yml.read_text()
    try:
        yml.write_text(before.replace("notes: ", "notes: checked by hand; ", 1) + "# a comment\n")
        assert "notes: checked by hand" in yml.read_text()
        dry = _snakemake(cwd, exp, results, "-n")
        assert "Nothing to be done" in dry.stdout + dry.stderr, dry.stdout[-2000:]
        yml.write_text(before.replace("fish: 3", "fish: 2", 1))
        dry = _snakemake(cwd, exp, results, "-n")
        jobs = _job_stats(dry.stdout + dry.stderr)
        assert jobs.get("track2d") == 2 and jobs.get("calibrate") == 1, jobs
    finally:
        yml.write_text(before)


def test_mono_workflow(tmp_path):
    exp = make_experiment(
        tmp_path / "mono", fish=3, frames=80, mono=True, seed=4, image_size=(480, 384), n_boards=6
    )
    _snakemake(tmp_path, exp, tmp_path / "results")
    out = tmp_path / "results" / "mono"
    assert (out / "tracks2d" / "top.csv").is_file()
    assert (out / "summary.csv").is_file() and (out / "calibration.yaml").is_file()
    assert not (out / "tracks3d.csv").exists()
    m = json.loads((out / "evaluation.json").read_text())["top"]
    assert m["mota"] >= 0.85, m
    report = (out / "report.html").read_text()
    assert "monocular (2D)" in report and "Evaluation against the ground truth" in report
    assert "Runtime: " in report and "track2d_top " in report  # from the rules' logs
    final = (out / "logs" / "report.log").read_text()
    assert "mono: 3 fish, 80 frames, monocular, mean coverage" in final


def test_zf3d_run_writes_the_contract_into_out(tmp_path):
    exp = make_experiment(
        tmp_path / "m2", fish=2, frames=40, mono=True, seed=5, image_size=(480, 384), n_boards=5
    )
    out = tmp_path / "custom_out"
    cfg = tmp_path / "more.yaml"
    cfg.write_text("overlay:\n  enabled: true\n")  # seen in the outputs: the file was used
    cmd = [sys.executable, "-m", "zf3d", "run", str(exp), "--out", str(out)]
    proc = subprocess.run(
        [*cmd, "--configfile", str(cfg)],
        env=_env(),
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "tracks2d" / "top.csv").is_file() and (out / "summary.csv").is_file()
    assert (out / "overlay" / "top.mp4").is_file()


def test_snakemake_lint_is_clean(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "snakemake",
            "--snakefile",
            str(REPO / "Snakefile"),
            "--lint",
            "--directory",
            str(tmp_path),
            "--config",
            f"experiments={tmp_path}",
        ],
        env=_env(),
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Lints for" not in proc.stdout + proc.stderr


def test_mono_workflow_with_a_tank_frame_gives_mm_on_the_plane(tmp_path):
    import numpy as np
    import yaml

    from zf3d.synth import TANK_MM, load_tank_pose, load_truth

    exp = make_experiment(
        tmp_path / "plane", fish=3, frames=80, mono=True, seed=4, image_size=(480, 384), n_boards=6
    )
    cams, gt3 = load_truth(exp)
    R, t = load_tank_pose(exp)  # tank -> world (top camera); tank z is depth, 0 = surface
    tx, ty, tz = TANK_MM
    corners = np.array([[x, y, z] for z in (0.0, tz) for x in (0.0, tx) for y in (0.0, ty)])
    pixels = cams["top"].project(corners @ R.T + t)
    cfg = yaml.safe_load((exp / "experiment.yaml").read_text())
    cfg["world"] = {
        "references": {"top": {"pixels": pixels.tolist(), "points_mm": corners.tolist()}}
    }
    (exp / "experiment.yaml").write_text(yaml.safe_dump(cfg))
    # fish in the tank frame; the swimming plane at their median depth
    tank = (gt3[["x", "y", "z"]].to_numpy() - t) @ R
    z0 = float(np.median(tank[:, 2]))
    (tmp_path / "planar.yaml").write_text(f"planar:\n  z_mm: {z0}\n")
    _snakemake(tmp_path, exp, tmp_path / "results", "--configfile", str(tmp_path / "planar.yaml"))
    out = tmp_path / "results" / "plane"
    for f in ["tracksplane.csv", "tracksplane.meta.yaml", "tracksplane.parquet", "tracksplane.nc"]:
        assert (out / f).is_file(), f
    plane = pd.read_csv(out / "tracksplane.csv")
    meta = yaml.safe_load((out / "tracksplane.meta.yaml").read_text())
    assert meta["frame"] == "tank" and meta["units"] == {"x,y": "mm"}
    # each truth point against the nearest tracked point of its frame
    truth = gt3.assign(tx=tank[:, 0], ty=tank[:, 1], dz=np.abs(tank[:, 2] - z0))
    err, bound = [], []
    for f, g in truth.groupby("frame"):
        p = plane[plane.frame == f][["x", "y"]].to_numpy()
        d = np.linalg.norm(p[None] - g[["tx", "ty"]].to_numpy()[:, None], axis=-1).min(axis=1)
        err += list(d)
        # off the plane by dz, a fish seen r mm off the optical axis lands r dz / D off
        off_axis = np.hypot(g["tx"] - tx / 2, g["ty"] - ty / 2)
        bound += list(off_axis * g["dz"] / 580.0 + 3.0)
    err, bound = np.array(err), np.array(bound)
    assert np.median(err) < 5.0, np.median(err)
    assert (err <= bound).mean() > 0.9, (err, bound)


def test_fuse3d_method_auto_runs_track3d_and_link_reruns_only_fuse3d(stereo_run, tmp_path):
    """The default (auto) follows the fish through the videos with the 3D particle filters;
    fuse3d.method: link reruns only fuse3d and what reads it."""
    import shutil

    import yaml

    exp, out = stereo_run
    meta = yaml.safe_load((out / "tracks3d.meta.yaml").read_text())
    assert meta["method"] == "track3d"  # every view has a video
    log = (out / "logs" / "fuse3d.log").read_text()
    assert "track3d:" in log
    assert "track3d: backward run:" in log  # the second pass, reconciled by body lengths
    assert "track3d: contact check:" in log  # every contact checked by body lengths
    t3 = pd.read_csv(out / "tracks3d.csv")
    assert sorted(t3["id"].unique()) == [0, 1, 2]
    assert (t3["sigma_mm"] > 0).all() and t3["reproj_px"].isna().all()
    assert (t3[[c for c in t3 if c.startswith("id_")]] >= 0).mean().min() > 0.8  # relabel2d
    results = tmp_path / "results"
    shutil.copytree(out.parent, results)  # copy2: the times stay, nothing upstream is stale
    override = tmp_path / "override.yaml"
    override.write_text("fuse3d:\n  method: link\n")
    # a new working directory has no record of the params: force fuse3d
    run = _snakemake(tmp_path, exp, results, "--configfile", str(override), "--forcerun", "fuse3d")
    jobs = _job_stats(run.stdout + run.stderr)
    assert jobs.get("fuse3d") == 1 and "track2d" not in jobs and "calibrate" not in jobs, jobs
    new = results / out.name
    assert yaml.safe_load((new / "tracks3d.meta.yaml").read_text())["method"] == "link"
    linked = pd.read_csv(new / "tracks3d.csv")
    assert sorted(linked["id"].unique()) == [0, 1, 2]
    assert linked["reproj_px"].notna().any()  # triangulated
    m = json.loads((new / "evaluation.json").read_text())["3d"]
    assert m["mota"] >= 0.85 and m["motp"] < 3.0, m

"""Determinism and resuming: the same input and seed give byte-identical tabular outputs,
also after a run killed half-way was started again.

The whole workflow runs twice on one synthetic stereo experiment, with ``--cores 2`` and
``--cores 1``, and every tabular output is compared by its sha256. The
tracker runs chunked with ``track2d.workers: 2``: the rule's ``threads`` are the workers
(capped by ``--cores``), so ``--cores 1`` tracks the chunks in one process and ``--cores 2``
in a pool of two. That is exactly what must not change the results.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from workflow_helpers import REPO, run_snakemake, venv_env

from zf3d.synth import make_experiment

pytestmark = pytest.mark.integration

# Hashed: the tables and the machine-readable results derived from them (calibration.yaml,
# the .meta.yaml files and the netCDF / HDF5 files hold no timestamps).
HASHED_SUFFIXES = {".csv", ".parquet", ".nc", ".yaml", ".json", ".ply"}
# Not hashed, on purpose:
# - logs/*: every line has a timestamp, and the stages log their runtimes (frames/s, "done
#   in ... s");
# - *.html: the report quotes the runtimes of the rules from their logs;
# - *.png, *.mp4 (figures, overlay videos): renderings of the hashed tables, whose encoders
#   write their own metadata (software versions); checking the tables they draw suffices;
# - .snakemake/ and hidden files: the workflow engine's bookkeeping, not our outputs (they
#   are outside the results folder anyway).
EXCLUDED_DIRS = {"logs"}

# chunks of 30 frames (+ 20 shared with the next chunk): a 100-frame video makes 3 chunks
CHUNKED = {"track2d": {"chunk_frames": 30, "chunk_overlap": 20, "workers": 2}}


def output_hashes(root: Path) -> dict[str, str]:
    """sha256 of every hashed output under ``root``, by path relative to ``root``."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if not path.is_file() or path.suffix not in HASHED_SUFFIXES:
            continue
        if EXCLUDED_DIRS & set(rel.parts[:-1]) or any(p.startswith(".") for p in rel.parts):
            continue
        out[rel.as_posix()] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def differences(a: dict[str, str], b: dict[str, str]) -> list[str]:
    """Paths present in only one of two hash maps, or with different hashes."""
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))


def test_output_hashes_see_a_changed_byte(tmp_path):
    """The comparison itself: one changed byte, a missing or an extra file is reported."""
    (tmp_path / "logs").mkdir()
    (tmp_path / "a.csv").write_text("frame,x\n0,1.0000\n")
    (tmp_path / "logs" / "a.log").write_text("12:00:00 done in 1.2 s\n")
    (tmp_path / "report.html").write_text("<p>Runtime: 3 s</p>")
    ref = output_hashes(tmp_path)
    assert list(ref) == ["a.csv"]
    (tmp_path / "logs" / "a.log").write_text("12:00:01 done in 1.3 s\n")
    assert differences(ref, output_hashes(tmp_path)) == []
    (tmp_path / "a.csv").write_text("frame,x\n0,1.0001\n")
    (tmp_path / "b.parquet").write_bytes(b"PAR1")
    assert differences(ref, output_hashes(tmp_path)) == ["a.csv", "b.parquet"]


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("determinism")
    exp = make_experiment(
        tmp / "exp", fish=3, frames=100, seed=11, image_size=(480, 384), n_boards=8
    )
    override = tmp / "chunked.json"
    override.write_text(json.dumps(CHUNKED))
    runs = {}
    # Two runs, into two results folders: equal bytes across core counts imply equal bytes
    # across repeats, and the outputs must not depend on where they are written (the
    # .meta.yaml files name the calibration relative to themselves).
    for name, cores in [("a", 2), ("c", 1)]:
        # the helper passes --cores 2; a later --cores wins (checked from the logs below)
        run_snakemake(tmp, exp, tmp / f"results_{name}", "--cores", str(cores),
                      "--configfile", str(override))  # fmt: skip
        runs[name] = tmp / f"results_{name}" / "exp"
    runs["exp"], runs["override"] = exp, override
    return runs


def _workers(out: Path, view: str) -> int:
    text = (out / "logs" / f"track2d_{view}.log").read_text()
    found = re.findall(r"in (\d+) chunks of about \d+ frames, (\d+) worker", text)
    assert found, text[-2000:]
    (chunks, workers), *_ = found
    assert int(chunks) > 1, text[-2000:]
    return int(workers)


def test_the_runs_track_in_chunks_with_the_cores_as_workers(two_runs):
    for view in ("top", "front"):
        assert [_workers(two_runs[k], view) for k in "ac"] == [2, 1]


def test_same_input_and_seed_give_identical_outputs_on_one_and_two_cores(two_runs):
    hashes = {k: output_hashes(out) for k, out in two_runs.items()}
    ref = hashes["a"]
    for must in ["calibration.yaml", "tracks2d/top.csv", "tracks2d/front.csv", "tracks3d.csv",
                 "summary.csv", "tracks3d.parquet", "tracks3d.kinematics.csv"]:  # fmt: skip
        assert must in ref, sorted(ref)
    diff = differences(ref, hashes["c"])
    assert not diff, f"--cores 2 vs --cores 1: differing outputs {diff}"


def test_chunks_as_separate_jobs_give_the_same_outputs(two_runs, tmp_path):
    """``track2d.chunk_jobs``: each chunk of a view is its own Snakemake job (on a cluster,
    one long recording in parallel), then one job joins them: the same bytes as the chunks
    tracked inside one job."""
    override = tmp_path / "chunk_jobs.json"
    override.write_text(json.dumps({"track2d": {**CHUNKED["track2d"], "chunk_jobs": True}}))
    results = tmp_path / "results"
    proc = run_snakemake(tmp_path, two_runs["exp"], results, "--configfile", str(override))
    jobs = re.findall(r"^\s*track2d_chunk\s+(\d+)$", proc.stdout + proc.stderr, re.M)
    assert jobs == ["6"], (proc.stdout + proc.stderr)[-3000:]  # 3 chunks x 2 views
    assert not (results / "exp" / "tracks2d" / "chunks").exists() or not any(
        (results / "exp" / "tracks2d" / "chunks").iterdir()
    ), "the chunk tables are temporary"
    diff = differences(output_hashes(two_runs["a"]), output_hashes(results / "exp"))
    assert not diff, f"chunk jobs vs chunks in one job: differing outputs {diff}"


def test_track2d_one_and_two_workers_write_identical_bytes(tmp_path):
    exp = make_experiment(
        tmp_path / "exp5", fish=5, frames=200, seed=12, image_size=(480, 384), n_boards=0
    )
    params = json.dumps({"chunk_frames": 60, "chunk_overlap": 40, "seed": 3})
    digests = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        proc = subprocess.run(
            [sys.executable, "-m", "zf3d", "track2d", str(exp), "--view", "top",
             "--out", str(out), "--params", params, "--workers", str(workers)],
            env=venv_env(), capture_output=True, text=True,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert f"{workers} worker(s)" in proc.stderr, proc.stderr[-3000:]
        digests[workers] = hashlib.sha256((out / "tracks2d" / "top.csv").read_bytes()).hexdigest()
    assert digests[1] == digests[2], "tracks2d/top.csv differs between --workers 1 and 2"


def _kill_while_tracking(cmd: list[str], out: Path) -> str | None:
    """Start ``cmd``, SIGKILL its whole process group while a view is being tracked and
    some other output is already complete; the view killed, or None if the view finished
    between the last look and the kill (tracking a short video takes about a second)."""

    def tracking() -> str | None:
        for view in ("top", "front"):
            log = out / "logs" / f"track2d_{view}.log"
            busy = log.is_file() and "chunks of about" in log.read_text()
            # the table is looked for last, right before the kill, to keep the race short
            if busy and output_hashes(out) and not (out / "tracks2d" / f"{view}.csv").exists():
                return view
        return None

    proc = subprocess.Popen(cmd, env=venv_env(), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.monotonic() + 300
    while (view := tracking()) is None:
        assert proc.poll() is None and time.monotonic() < deadline, "no kill point was seen"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    return None if (out / "tracks2d" / f"{view}.csv").exists() else view


def test_a_run_killed_during_tracking_resumes_to_the_same_outputs(two_runs, tmp_path):
    """SIGKILL to the whole run (snakemake and its jobs) while the views are tracked; then
    ``--unlock`` (the kill leaves Snakemake's lock) and the same command again."""
    exp, override = two_runs["exp"], str(two_runs["override"])
    # a kill that comes too late (the view done in the meantime) is tried again from
    # scratch: the point is a kill in the middle of tracking, not the timing of one try
    for attempt in range(5):
        workdir = tmp_path / f"try{attempt}"
        results = workdir / "results"
        cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
               "--cores", "2", "--configfile", override, "--directory", str(workdir),
               "--config", f"experiments={exp}", f"results={results}"]  # fmt: skip
        out = results / "exp"
        if _kill_while_tracking(cmd, out) is not None:
            break
    else:
        pytest.fail("five kills in a row came after the view was tracked")
    # what the kill left is complete (the same bytes as the uninterrupted run): outputs are
    # written under a temporary name and renamed when whole
    left = output_hashes(out)
    ref = output_hashes(two_runs["a"])
    assert left and not [f for f in left if left[f] != ref.get(f)], left
    again = [*cmd[:3], "--unlock", *cmd[3:]]
    subprocess.run(again, env=venv_env(), check=True, capture_output=True)
    run_snakemake(workdir, exp, results, "--configfile", override)
    diff = differences(ref, output_hashes(out))
    assert not diff, f"resumed run differs from the uninterrupted one: {diff}"

"""The workflow on a real SLURM cluster: one node on localhost, the slurm executor plugin.

Select with ``pytest -m slurm``. It runs in CI (``make test`` installs ``slurm-wlm`` and
``munge``); it skips, with the reason, where those or root are missing.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pandas as pd
import pytest
from slurm_cluster import LocalSlurm, why_not
from workflow_helpers import REPO, venv_env

from zf3d.synth import make_experiment

pytestmark = [pytest.mark.integration, pytest.mark.slurm]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    reason = why_not()
    if reason:
        pytest.skip(reason)
    pytest.importorskip("snakemake_executor_plugin_slurm")
    slurm = LocalSlurm(tmp_path_factory.mktemp("slurm")).start()
    yield slurm
    slurm.stop()


def _squeue_names(slurm) -> list[str]:
    proc = subprocess.run(
        ["squeue", "--states=all", "--noheader", "--format=%j|%T"],
        env=slurm.env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return proc.stdout.split()


def test_stereo_workflow_runs_through_the_slurm_executor(cluster, tmp_path):
    exp = make_experiment(
        tmp_path / "exp", fish=2, frames=60, seed=3, image_size=(480, 384), n_boards=8
    )
    env = venv_env()
    env["SLURM_CONF"] = cluster.env["SLURM_CONF"]
    env["PATH"] = cluster.env["PATH"].replace(os.environ.get("PATH", ""), env["PATH"], 1)
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
           "--directory", str(tmp_path), "--profile", str(REPO / "profiles" / "slurm"),
           # the test cluster has no job accounting, and the jobs are seconds long
           "--slurm-status-command", "squeue", "--slurm-init-seconds-before-status-checks", "2",
           "--jobs", "4", "--latency-wait", "5",
           "--config", f"experiments={exp}", f"results={tmp_path / 'results'}"]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, (proc.stderr[-4000:], cluster.logs())
    out = tmp_path / "results" / "exp"
    tracks = pd.read_csv(out / "tracks3d.csv", comment="#")
    assert set(tracks["id"]) == {0, 1} and tracks["frame"].nunique() == 60
    for f in ("calibration.yaml", "tracks2d/top.csv", "tracks2d/front.csv", "report.html"):
        assert (out / f).is_file(), f
    # every rule really ran as a SLURM job: the plugin names them by the run's id, and
    # squeue (MinJobAge 600 s) still lists them, all COMPLETED
    states = [line.split("|")[1] for line in _squeue_names(cluster)]
    n_jobs = proc.stderr.count("has been submitted with SLURM jobid")
    assert n_jobs >= 5 and len(states) >= n_jobs, (n_jobs, states)
    assert set(states) == {"COMPLETED"}, states

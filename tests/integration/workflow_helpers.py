"""Helpers for the end-to-end tests: run the workflow as a user would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def venv_env() -> dict:
    """The environment with this interpreter's bin folder first (the rules call `zf3d`)."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def run_snakemake(workdir, exp, results, *extra) -> subprocess.CompletedProcess:
    """``snakemake --cores 2 --config experiments=EXP results=RESULTS`` in ``workdir``.

    ``extra`` arguments go before ``--config``; the run must succeed.
    """
    cmd = [sys.executable, "-m", "snakemake", "--snakefile", str(REPO / "Snakefile"),
           "--cores", "2", "--directory", str(workdir), *extra,
           "--config", f"experiments={exp}", f"results={results}"]  # fmt: skip
    proc = subprocess.run(cmd, env=venv_env(), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc

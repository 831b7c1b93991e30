"""3D-ZeF: import a real sequence and run the 3D stages on its unlabelled detections."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from workflow_helpers import run_snakemake

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"


@pytest.mark.parametrize("name, n_fish, n_frames", [("01", 2, 7188), ("02", 5, 900)])
def test_import_and_track_sequence(tmp_path, name, n_fish, n_frames):
    seq = DATA / "3dzef" / name
    if not seq.is_dir():
        pytest.skip(f"{seq} is absent (real data lives in ../shared/data next to the checkout)")
    from zf3d.io.zef import import_sequence

    exp = import_sequence(seq, tmp_path / f"zef{name}")
    det = pd.read_csv(exp / "detections" / "top.csv")
    assert {"frame", "x", "y", "major", "minor", "angle", "occluded"} <= set(det.columns)
    assert det["frame"].min() == 0 and det["frame"].max() == n_frames - 1
    gt = pd.read_csv(exp / "gt" / "tracks3d.csv")
    assert gt["id"].nunique() == n_fish and gt["z"].between(0, 150).all()  # mm, depth

    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("evaluate:\n  threshold_mm: 5.0\n")  # the benchmark's protocol: 0.5 cm
    run_snakemake(tmp_path, exp, tmp_path / "res", "--configfile", str(cfg))
    m = json.loads((tmp_path / "res" / f"zef{name}" / "evaluation.json").read_text())["3d"]
    # Issue 5's target from unlabelled ground-truth detections: MOTA >= 0.99, IDF1 >= 0.98
    # (a naive tracker: MOTA / IDF1 0.98 / 0.92 on 01, 0.92 / 0.69 on 02). Measured 2026-12-12:
    # 01: 0.995 / 0.998, 02: 1.000 / 1.000, MOTP ~0.6 mm.
    assert m["mota"] >= 0.99 and m["idf1"] >= 0.98 and m["motp"] < 1.0, m
    t3 = pd.read_csv(tmp_path / "res" / f"zef{name}" / "tracks3d.csv")
    assert sorted(t3["id"].unique()) == list(range(n_fish))

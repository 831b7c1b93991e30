"""Monocular legacy mode end to end on the real videos of ../shared/data.

One Snakemake run over three single-view experiments built from the shared data: the
idtracker.ai video (8 fish, MPEG-4 .avi), the FastTrack image sequence (14 fish, PGM
frames) and the first 150 frames of the fish100 video (about 100 fish, H.264; cut to keep
the suite short). Each must give exactly its number of identities in every frame from the
first, and the whole output contract of a monocular experiment.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import pandas as pd
import pytest
import yaml
from workflow_helpers import run_snakemake

pytestmark = pytest.mark.integration
DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
FISH100_FRAMES = 150

if not (DATA / "idtracker" / "test_A.avi").is_file():
    pytest.skip(f"{DATA}: shared real data absent", allow_module_level=True)


def _experiment(root: Path, name: str, fish: int, fps: float | None) -> Path:
    exp = root / name
    (exp / "videos").mkdir(parents=True)
    cfg = {"fish": fish, "views": ["top"], **({"fps": fps} if fps else {})}
    (exp / "experiment.yaml").write_text(yaml.safe_dump(cfg))
    return exp


def _cut(src: Path, dst: Path, n: int) -> None:
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS)
    writer = None
    for _ in range(n):
        ok, frame = cap.read()
        if not ok:
            break
        if writer is None:
            h, w = frame.shape[:2]
            writer = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        writer.write(frame)
    cap.release()
    writer.release()


@pytest.fixture(scope="module")
def real_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("real")
    exps = tmp / "experiments"
    a = _experiment(exps, "idtracker", 8, None)  # fps from the video (28.07)
    (a / "videos" / "top.avi").symlink_to(DATA / "idtracker" / "test_A.avi")
    # FastTrack gives no frame rate for its images: 30 fps assumed (speeds only)
    b = _experiment(exps, "fasttrack", 14, 30.0)
    (b / "videos" / "top").symlink_to(DATA / "fasttrack" / "images")
    c = _experiment(exps, "fish100", 100, None)
    _cut(DATA / "fish100" / "sampleVideo.mp4", c / "videos" / "top.mp4", FISH100_FRAMES)
    run_snakemake(tmp, exps, tmp / "results")
    return tmp / "results"


@pytest.mark.parametrize(
    "name,fish,frames", [("idtracker", 8, 501), ("fasttrack", 14, 200), ("fish100", 100, 150)]
)
def test_real_monocular_experiment(real_runs, name, fish, frames):
    out = real_runs / name
    t = pd.read_csv(out / "tracks2d" / "top.csv")
    assert t["id"].nunique() == fish  # never more identities than fish
    per_frame = t.groupby("frame")["id"].nunique()
    # every frame from the first one where the blobs hold all fish has all of them
    assert (per_frame == fish).all() and per_frame.index.max() == frames - 1
    assert per_frame.index.min() <= 5, per_frame.index.min()
    for f in [
        "summary.csv",
        "trajectories.png",
        "report.html",
        "tracks2d/top.parquet",
        "tracks2d/top.kinematics.csv",
        "tracks2d/top.nc",
        "logs/track2d_top.log",
        "logs/report.log",
    ]:
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    assert not (out / "tracks3d.csv").exists() and not (out / "calibration.yaml").exists()
    summary = pd.read_csv(out / "summary.csv")
    assert len(summary) == fish and (summary["coverage"] > 0.95).all()
    report = (out / "report.html").read_text()
    assert "monocular (2D)" in report and f"{fish} fish, {frames} frames" in report
    assert "No calibration" in report
    kin = pd.read_csv(out / "tracks2d" / "top.kinematics.csv")
    assert len(kin) == len(t) and kin["speed"].notna().mean() > 0.9

import json
import re

import cv2
import numpy as np
import pytest

from zf3d.cli import main
from zf3d.errors import Zf3dError
from zf3d.io.experiment import find_experiments, load_experiment
from zf3d.io.video import FrameSource
from zf3d.overlay import ARENA_COLOUR


def _video(path, n=3, size=(32, 24)):
    path.parent.mkdir(parents=True, exist_ok=True)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, size, False)
    for i in range(n):
        w.write(np.full(size[::-1], 10 * i, np.uint8))
    w.release()


def _exp(tmp_path, text="fish: 3\n", views=("top", "front"), n=3):
    tmp_path.mkdir(parents=True, exist_ok=True)
    (tmp_path / "experiment.yaml").write_text(text)
    for v in views:
        _video(tmp_path / "videos" / f"{v}.mp4", n=n)
    return tmp_path


def test_views_default_to_videos_found(tmp_path):
    exp = load_experiment(_exp(tmp_path))
    assert exp.views == ["front", "top"] and exp.fish == 3 and exp.stereo
    assert exp.video("top").name == "top.mp4"


def test_missing_yaml_and_fish(tmp_path):
    with pytest.raises(Zf3dError, match="experiment.yaml: missing"):
        load_experiment(tmp_path)
    _exp(tmp_path, text="fps: 30\n")
    with pytest.raises(Zf3dError, match="'fish' is a required property"):
        load_experiment(tmp_path)


def test_unknown_key_and_wrong_type(tmp_path):
    _exp(tmp_path, text="fish: 3\nfihs: 2\n")
    with pytest.raises(Zf3dError, match="fihs.*allowed keys"):
        load_experiment(tmp_path)
    (tmp_path / "experiment.yaml").write_text("fish: three\n")
    with pytest.raises(Zf3dError, match="fish: 'three' is not of type 'integer'"):
        load_experiment(tmp_path)


def test_declared_view_without_video(tmp_path):
    _exp(tmp_path, text="fish: 2\nviews: [top, side]\n")
    with pytest.raises(Zf3dError, match="no video for view 'side'"):
        load_experiment(tmp_path)


def test_image_folder_source(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in (10, 2, 1):
        cv2.imwrite(str(d / f"frame_{i}.png"), np.full((8, 9), i, np.uint8))
    src = FrameSource(d)
    assert len(src) == 3 and src.size == (9, 8)
    assert [int(f[0, 0]) for f in src] == [1, 2, 10]


def test_empty_video_is_a_clear_error(tmp_path):
    bad = tmp_path / "top.mp4"
    bad.write_bytes(b"")
    with pytest.raises(Zf3dError, match="empty file"):
        FrameSource(bad)
    bad.write_text("frame,x,y\n")
    with pytest.raises(Zf3dError, match="not a video FFmpeg can open"):
        FrameSource(bad)


def test_find_experiments_in_folder(tmp_path):
    for name in ("b", "a"):
        _exp(tmp_path / name)
    (tmp_path / "not_an_experiment").mkdir()
    assert [p.name for p in find_experiments(str(tmp_path))] == ["a", "b"]


def test_cli_reports_one_line_and_exit_2(tmp_path, capsys):
    _exp(tmp_path, views=("top",), n=3)
    _video(tmp_path / "videos" / "front.mp4", n=5)
    out = tmp_path / "out"
    rc = main(["track2d", str(tmp_path), "--view", "top", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert "different frame counts" in err[-1] and "front.mp4: 5" in err[-1]
    assert not out.exists()  # nothing half-written


def test_cli_evaluate_writes_json(tmp_path, capsys):
    table = tmp_path / "t.csv"
    table.write_text("frame,id,x,y,z\n0,0,1,2,3\n1,0,1,2,3\n")
    rc = main(
        [
            "evaluate",
            str(table),
            str(table),
            "--threshold",
            "10",
            "--json",
            str(tmp_path / "m.json"),
        ]
    )
    assert rc == 0
    assert "MOTA" in capsys.readouterr().out
    assert json.loads((tmp_path / "m.json").read_text())["mota"] == 1.0


def test_cli_evaluate_leaves_crossing_partners_out(tmp_path, capsys):
    # fish 1 drops out in frame 1 (crossing fish 0, kept at the blob's centre, x = 5);
    # the result follows both fish (x = 0 and 10): 5 px off that row, beyond the 3 px
    # match. Fish 2, far away, keeps frame 1 in the scoring.
    gt = tmp_path / "gt.csv"
    gt.write_text(
        "frame,id,x,y\n0,0,0,0\n0,1,10,0\n0,2,99,0\n1,0,5,0\n1,2,99,0\n"
        "2,0,0,0\n2,1,10,0\n2,2,99,0\n"
    )
    res = tmp_path / "res.csv"
    res.write_text(
        "frame,id,x,y\n" + "".join(f"{f},0,0,0\n{f},1,10,0\n{f},2,99,0\n" for f in range(3))
    )
    args = ["evaluate", str(res), str(gt), "--threshold", "3", "--frames", "gt", "--n-objects", "3"]
    assert main([*args, "--json", str(tmp_path / "a.json")]) == 0
    assert main([*args, "--crossing-radius", "6", "--json", str(tmp_path / "b.json")]) == 0
    full, bodies = (json.loads((tmp_path / f).read_text()) for f in ("a.json", "b.json"))
    assert full["num_frames"] == bodies["num_frames"] == 3
    assert full["num_misses"] == 1 and full["num_false_positives"] == 1
    assert bodies["num_misses"] == 0 and bodies["num_false_positives"] == 0
    capsys.readouterr()
    assert main([*args, "--crossing-radius", "0"]) == 2
    assert "--crossing-radius 0.0: must be a positive distance" in capsys.readouterr().err
    assert main([*args[:-2], "--crossing-radius", "6"]) == 2
    assert "needs --n-objects" in capsys.readouterr().err


def test_cli_mono_detections_are_linked(tmp_path):
    import pandas as pd

    (tmp_path / "experiment.yaml").write_text("fish: 2\nviews: [top]\n")
    (tmp_path / "detections").mkdir()
    t = np.arange(30)
    det = pd.concat(
        [
            pd.DataFrame({"frame": t, "x": 20.0 + 2 * t, "y": 20.0}),
            pd.DataFrame({"frame": t, "x": 80.0 - 2 * t, "y": 60.0}),
        ]
    )
    det.to_csv(tmp_path / "detections" / "top.csv", index=False)
    assert main(["track2d", str(tmp_path), "--view", "top", "--out", str(tmp_path / "out")]) == 0
    out = pd.read_csv(tmp_path / "out" / "tracks2d" / "top.csv")
    assert sorted(out["id"].unique()) == [0, 1] and (out.groupby("frame").size() == 2).all()
    # each id stays on its line
    assert (out.groupby("id")["y"].std() < 1.0).all()


def _arena_experiment(root, arena: str = "") -> None:
    """One dark fish swimming inside x < 120 and a fish-sized dark blob that wanders about
    outside it (x > 140): a neighbouring tank, say."""
    import cv2

    (root / "videos" / "top").mkdir(parents=True)
    (root / "experiment.yaml").write_text(f"fish: 1\nviews: [top]\n{arena}")
    for t in range(40):
        img = np.full((100, 200), 200, np.uint8)
        cv2.ellipse(img, (30 + 2 * t, 50), (10, 3), 0, 0, 360, 40, -1)
        cv2.ellipse(img, (170, 20 + 2 * t), (10, 3), 90, 0, 360, 40, -1)
        cv2.imwrite(str(root / "videos" / "top" / f"{t:04d}.png"), img)


def test_arena_keeps_what_lies_outside_it_out_of_the_tracks(tmp_path, capsys):
    import pandas as pd

    _arena_experiment(tmp_path / "whole")
    # without an arena, the second blob is a second fish: refused as more than declared
    whole = ["track2d", str(tmp_path / "whole"), "--view", "top", "--out", str(tmp_path / "o")]
    assert main(whole) == 2
    assert "2 fish-sized blobs" in capsys.readouterr().err.strip().splitlines()[-1]
    exp = tmp_path / "arena"
    _arena_experiment(exp, "arena:\n  top: [[0, 0], [130, 0], [130, 100], [0, 100]]\n")
    assert main(["track2d", str(exp), "--view", "top", "--out", str(exp / "out")]) == 0
    out = pd.read_csv(exp / "out" / "tracks2d" / "top.csv")
    assert len(out) == 40 and out["x"].max() < 120
    np.testing.assert_allclose(out["x"], 30 + 2 * out["frame"], atol=1.0)


def _round_arena_experiment(root) -> None:
    """A round tank (wall centre (100, 100), radius 80 px) with one fish inside, and a
    fish-sized blob wandering outside it along the image's left edge."""
    import cv2

    (root / "videos" / "top").mkdir(parents=True)
    (root / "experiment.yaml").write_text("fish: 1\nviews: [top]\narena: {top: auto}\n")
    rng = np.random.default_rng(0)
    for t in range(40):
        img = np.full((200, 200), 200.0)
        cv2.circle(img, (100, 100), 80, 120, 3)
        cv2.ellipse(img, (50 + 2 * t, 100), (10, 3), 0, 0, 360, 40, -1)
        cv2.ellipse(img, (8, 20 + 4 * t), (6, 3), 90, 0, 360, 40, -1)
        img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(root / "videos" / "top" / f"{t:04d}.png"), img)


def test_arena_auto_finds_the_round_tank_and_tracks_inside_it(tmp_path, capsys):
    import pandas as pd

    exp = tmp_path / "round"
    _round_arena_experiment(exp)
    out = tmp_path / "out"
    assert main(["track2d", str(exp), "--view", "top", "--out", str(out)]) == 0
    found = re.search(
        r"round arena wall at \(([\d.]+), ([\d.]+)\) px, radius ([\d.]+)", capsys.readouterr().err
    )
    assert found, "the log gives the wall found"
    np.testing.assert_allclose([float(v) for v in found.groups()], [100, 100, 80], atol=2.0)
    tracks = pd.read_csv(out / "tracks2d" / "top.csv")
    assert len(tracks) == 40
    np.testing.assert_allclose(tracks["x"], 50 + 2 * tracks["frame"], atol=1.0)
    # the overlay draws the same outline (grey) around the tank
    video = out / "overlay_top.mp4"
    args = ["overlay", str(exp), str(out / "tracks2d" / "top.csv"), "--view", "top"]
    assert main([*args, "--out", str(video)]) == 0
    still = cv2.imread(str(video.with_suffix(".png")))
    ring = still[100, 180 : 183 + 1].astype(int)  # the wall's right-hand side, +1 % slack
    assert (np.abs(ring - ARENA_COLOUR).sum(axis=1) < 40).any(), ring
    # the whole image without the arena: the outside blob is a second fish, refused
    (exp / "experiment.yaml").write_text("fish: 1\nviews: [top]\n")
    assert main(["track2d", str(exp), "--view", "top", "--out", str(tmp_path / "o2")]) == 2


def test_arena_auto_without_a_round_tank_says_what_to_give_instead(tmp_path, capsys):
    root = tmp_path / "rect"
    _arena_experiment(root, "arena: {top: auto}\n")
    assert main(["track2d", str(root), "--view", "top", "--out", str(root / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "experiment.yaml: arena top" in err and "no round arena" in err and "[[x, y]" in err
    assert not (root / "out" / "tracks2d").exists()


def test_check_reports_the_arena_and_refuses_a_bad_one_before_the_run(tmp_path, capsys):
    import yaml

    exp = tmp_path / "round"
    _round_arena_experiment(exp)
    assert main(["check", str(exp), "--out", str(tmp_path / "check.yaml")]) == 0
    arena = yaml.safe_load((tmp_path / "check.yaml").read_text())["views"]["top"]["arena"]
    assert arena["from"] == "auto" and arena["points"] == 360
    # the wall at (100, 100), radius 80, with 1 % slack
    np.testing.assert_allclose(arena["bounds_px"], [19.2, 19.2, 180.8, 180.8], atol=2.5)
    bad = tmp_path / "rect"
    _arena_experiment(bad, "arena:\n  top: [[0, 0], [300, 0], [10, 10]]\n")
    assert main(["check", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "experiment.yaml: arena top" in err and "lies outside the 200x100" in err, err


def test_arena_errors_name_the_file_and_the_value(tmp_path, capsys):
    bad = {
        "arena:\n  side: [[0, 0], [10, 0], [10, 10]]\n": "arena names 'side'",
        "arena:\n  top: [[0, 0], [300, 0], [10, 10]]\n": "[300.0, 0.0] lies outside the 200x100",
        "arena:\n  top: round\n": "arena/top: 'round'; expected a polygon [[x, y], ...] of >= 3",
    }
    for i, (yml, msg) in enumerate(bad.items()):
        root = tmp_path / f"e{i}"
        _arena_experiment(root, yml)
        assert main(["track2d", str(root), "--view", "top", "--out", str(root / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert msg in err and "experiment.yaml" in err, err
        assert not (root / "out" / "tracks2d").exists()

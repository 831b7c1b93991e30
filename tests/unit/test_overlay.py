import cv2
import numpy as np
import pandas as pd
import pytest

from zf3d.cli import main
from zf3d.errors import Zf3dError
from zf3d.io.video import FrameSource
from zf3d.overlay import REQUIRED_COLUMNS, draw_frame, id_colour, write_overlay
from zf3d.synth import make_experiment

BG = 128


def _rows(*fish, frame=0):
    """Track rows of one frame from (id, x, y, angle[, coasting]) tuples; 30 x 8 px fish."""
    rows = [
        {
            "frame": frame,
            "id": f[0],
            "x": f[1],
            "y": f[2],
            "major": 30.0,
            "minor": 8.0,
            "angle": f[3],
            "n_in_blob": 1,
            "coasting": f[4] if len(f) > 4 else False,
        }
        for f in fish
    ]
    return pd.DataFrame(rows)


def _near(img, x, y, colour, r=1, tol=40):
    """Whether a pixel within ``r`` of (x, y) is within ``tol`` of ``colour`` (BGR)."""
    patch = img[y - r : y + r + 1, x - r : x + r + 1].astype(int)
    return bool((np.abs(patch - np.array(colour)).max(axis=2) <= tol).any())


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("ovl")
    exp = make_experiment(
        root / "e", fish=2, frames=20, mono=True, seed=0, image_size=(160, 128), n_boards=0
    )
    t = pd.read_csv(exp / "gt" / "tracks2d" / "top.csv", comment="#")
    for col, v in (("major", 24.0), ("minor", 6.0), ("angle", 0.0)):
        if col not in t.columns:
            t[col] = v
    csv = root / "top.csv"
    t.to_csv(csv, index=False)
    return exp, t, csv


def test_draw_frame_colours_the_fish_and_leaves_far_pixels():
    img = np.full((100, 160), BG, np.uint8)
    out = draw_frame(img, _rows((3, 60.0, 55.0, 0.0)))
    c = id_colour(3)
    assert out.shape == (100, 160, 3) and out.dtype == np.uint8
    assert (img == BG).all()  # input untouched
    assert tuple(out[55, 60]) == c  # dot on the tracked point
    assert _near(out, 75, 55, c)  # ellipse end: major is the full length, 15 px each side
    assert _near(out, 60, 51, c)  # minor half-axis 4 px
    assert (out[75:, :30] == BG).all() and (out[:, 120:] == BG).all()
    assert (out[:8, :40] != BG).any()  # the header
    # Grey and BGR frames give the same picture.
    bgr = draw_frame(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), _rows((3, 60.0, 55.0, 0.0)))
    assert np.array_equal(out, bgr)


@pytest.mark.parametrize(
    "angle, head, tail", [(0.0, (79, 55), (41, 55)), (90.0, (60, 74), (60, 36))]
)
def test_head_tick_points_along_angle_y_down(angle, head, tail):
    img = np.full((110, 160), BG, np.uint8)
    out = draw_frame(img, _rows((0, 60.0, 55.0, angle)))
    assert _near(out, *head, id_colour(0), r=1)
    assert not _near(out, *tail, id_colour(0), r=1, tol=60)


def test_same_id_same_colour_across_frames():
    img = np.full((100, 160), BG, np.uint8)
    a = draw_frame(img, _rows((5, 40.0, 50.0, 0.0), (1, 120.0, 50.0, 0.0), frame=0))
    b = draw_frame(img, _rows((2, 40.0, 50.0, 0.0), (5, 110.0, 70.0, 30.0), frame=1))
    assert tuple(a[50, 40]) == tuple(b[70, 110]) == id_colour(5)
    assert tuple(b[50, 40]) == id_colour(2) != id_colour(5)
    colours = [id_colour(k) for k in range(20)]
    assert len(set(colours)) == 20 and colours == [id_colour(k) for k in range(20)]


def test_trail_fades_and_coasting_is_lighter():
    img = np.full((100, 200), BG, np.uint8)
    hist = pd.concat([_rows((0, 20.0 + 5 * f, 60.0, 0.0), frame=f) for f in range(21)])
    out = draw_frame(img, hist[hist.frame == 20], trail_rows=hist, trail=20)
    old, new = out[60, 27].astype(int), out[60, 95].astype(int)  # frame 1 and 15 of the trail
    c = np.array(id_colour(0))
    assert np.abs(new - c).sum() < np.abs(old - c).sum() and (old != BG).any()
    assert (out[60, :18] == BG).all()  # frame 0 is beyond the 20-frame trail
    solid = draw_frame(img, _rows((0, 100.0, 50.0, 20.0)))
    dashed = draw_frame(img, _rows((0, 100.0, 50.0, 20.0, True)))
    ring = np.zeros((100, 200), bool)
    ring[35:66, 80:111] = True  # the ellipse, without the head tick and the label
    ring[46:55, 96:105] = False  # nor the dot
    n_solid, n_dashed = ((x != BG).any(axis=2)[ring].sum() for x in (solid, dashed))
    assert 0 < n_dashed < 0.8 * n_solid


def test_write_overlay_video_and_still(synth, tmp_path):
    exp, t, _ = synth
    src = FrameSource(exp / "videos" / "top.mp4")
    out = tmp_path / "o" / "ov.mp4"
    res = write_overlay(src, t, out, trail=5)
    assert res["frames"] == 20 and res["ids"] == 2 and res["still_frame"] == 9
    cap = cv2.VideoCapture(str(out))
    n, shape = 0, None
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n, shape = n + 1, f.shape
    cap.release()
    assert n == 20 and shape == (128, 160, 3)
    assert cv2.imread(str(out.with_suffix(".png"))).shape == (128, 160, 3)
    assert sorted(p.name for p in out.parent.iterdir()) == ["ov.mp4", "ov.png"]  # no temp files
    # A sub-range at half size.
    res = write_overlay(src, t, out, start=5, frames=10, scale=0.5)
    assert res["frames"] == 10 and res["size"] == (80, 64) and res["still_frame"] == 9
    assert FrameSource(out).n_frames == 10 and FrameSource(out).size == (80, 64)


class _Breaks:
    """A frame source whose decoding fails after 3 frames."""

    def __init__(self, src):
        self.path, self.size, self.fps, self._src = src.path, src.size, src.fps, src

    def __len__(self):
        return len(self._src)

    def __iter__(self):
        for i, f in enumerate(self._src):
            if i == 3:
                raise Zf3dError("decoder broke")
            yield f


def test_bad_input_raises_and_leaves_no_output(synth, tmp_path):
    exp, t, _ = synth
    src = FrameSource(exp / "videos" / "top.mp4")
    out = tmp_path / "ov.mp4"
    cases = [
        (t.drop(columns=["major"]), {}, "missing column.*major"),
        (t, {"start": 20}, "--start 20 is past the end"),
        (t.assign(frame=t.frame + 15), {}, "frames up to 34"),
        (t[t.frame < 5], {"start": 10}, "no track rows in frames 10..19"),
        (t.assign(id=t.id.astype(float).where(t.frame != 3)), {}, "id nan is not an integer"),
        (t.assign(x=t.x.astype(str).where(t.frame != 3, "a")), {}, "x 'a' is not a number"),
        (t, {"scale": 0.0}, "--scale"),
        (t, {"frames": 0}, "--frames"),
    ]
    for tracks, kw, msg in cases:
        with pytest.raises(Zf3dError, match=msg):
            write_overlay(src, tracks, out, **kw)
    with pytest.raises(Zf3dError, match="decoder broke"):
        write_overlay(_Breaks(src), t, out)
    with pytest.raises(Zf3dError, match="ending in .mp4"):
        write_overlay(src, t, tmp_path / "ov.avi")
    assert list(tmp_path.iterdir()) == []


def test_cli_overlay(synth, tmp_path, capsys):
    exp, t, csv = synth
    out = tmp_path / "ov.mp4"
    args = ["overlay", str(exp), str(csv), "--out", str(out), "--frames", "4", "--trail", "2"]
    assert main([*args, "--view", "top"]) == 0
    assert FrameSource(out).n_frames == 4 and out.with_suffix(".png").is_file()
    assert main([*args, "--view", "side"]) == 2
    assert "no view 'side'" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    t.drop(columns=["angle"]).to_csv(bad, index=False)
    assert (
        main(["overlay", str(exp), str(bad), "--view", "top", "--out", str(tmp_path / "b.mp4")])
        == 2
    )
    assert "missing column(s) angle" in capsys.readouterr().err
    assert not (tmp_path / "b.mp4").exists()
    # A view with detections only has no video to draw on.
    det = tmp_path / "det"
    (det / "detections").mkdir(parents=True)
    (det / "experiment.yaml").write_text("fish: 2\n")
    t[["frame", "x", "y"]].to_csv(det / "detections" / "top.csv", index=False)
    assert main(["overlay", str(det), str(csv), "--view", "top", "--out", str(out)]) == 2
    assert "has only detections" in capsys.readouterr().err
    assert set(REQUIRED_COLUMNS) <= set(t.columns)

"""Frame sources: windows of a video or an image folder (views with a frame offset)."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from zf3d.errors import Zf3dError
from zf3d.io.video import FrameSource


def _numbered(n: int) -> list[np.ndarray]:
    """Frames whose grey level says their index."""
    return [np.full((48, 64), 2 * i + 20, np.uint8) for i in range(n)]


@pytest.fixture(params=["folder", "video"])
def source(request, tmp_path):
    frames = _numbered(100)
    if request.param == "folder":
        for i, f in enumerate(frames):
            cv2.imwrite(str(tmp_path / f"f{i:04d}.png"), f)
        return FrameSource(tmp_path)
    path = tmp_path / "v.avi"  # FFV1: lossless, the grey levels survive
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30, (64, 48))
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    out.release()
    return FrameSource(path)


def _index(frame: np.ndarray) -> int:
    return int(round((float(np.median(frame)) - 20) / 2))


def test_window_numbers_frames_from_its_start(source):
    win = source.window(30, 80)
    assert len(win) == 50 and win.offset == 30 and len(source) == 100
    assert [_index(f) for f in win.frames(0, 3)] == [30, 31, 32]
    assert [_index(f) for f in win.frames(48)] == [78, 79]  # stops at the window's end
    assert [_index(f) for f in win.sample(3)] == [30, 54, 79]
    inner = win.window(10, 20)  # a window of a window: offsets add up
    assert inner.offset == 40 and [_index(f) for f in inner.frames(0, 2)] == [40, 41]
    # worker processes get the window, not the whole file
    again = pickle.loads(pickle.dumps(win))
    assert [_index(f) for f in again.frames(0, 1)] == [30]


@pytest.mark.parametrize("start,stop", [(-1, 10), (10, 10), (90, 101)])
def test_window_outside_the_source_is_an_error(source, start, stop):
    with pytest.raises(Zf3dError, match="outside its 100 frames"):
        source.window(start, stop)


def test_masked_source_zeroes_outside_the_arena_everywhere_it_reads(source):
    arena = source.masked([[10, 5], [40, 5], [40, 30], [10, 30]])
    outside = np.ones((48, 64), bool)
    outside[5:31, 10:41] = False  # the filled polygon includes its edges
    reads = [
        *arena.frames(3, 5),
        *arena.sample(3),
        *arena.window(50, 60).frames(0, 1),
        *pickle.loads(pickle.dumps(arena)).frames(0, 1),
    ]
    for f in reads:
        assert not f[outside].any() and (f[~outside] > 0).all()
    assert [_index(f[~outside]) for f in arena.frames(3, 5)] == [3, 4]
    assert _index(next(iter(source))) == 0 and next(iter(source))[0, 0] > 0  # unchanged
    with pytest.raises(Zf3dError, match="lies outside the 64x48 image"):
        source.masked([[0, 0], [70, 0], [0, 10]])
    with pytest.raises(Zf3dError, match=">= 3 points"):
        source.masked([[0, 0], [10, 10]])


def test_a_late_start_is_sought_and_gives_the_decoded_frames(source, monkeypatch):
    import zf3d.io.video as video

    monkeypatch.setattr(video, "SEEK_MIN_GAP", 10)
    calls = []
    real = video.seek_exact

    def seek(cap, f):
        img = real(cap, f)
        calls.append((f, img is not None))
        return img

    monkeypatch.setattr(video, "seek_exact", seek)
    assert [_index(f) for f in source.frames(60, 64)] == [60, 61, 62, 63]
    assert [_index(f) for f in source.window(40, 90).frames(30, 32)] == [70, 71]
    assert [_index(f) for f in source.frames(5, 7)] == [5, 6]  # near the start: decoded
    # a folder of images needs no seek; a video is sought to file frames 60 and 70, and
    # the timestamps confirm both
    assert calls == ([] if source._files is not None else [(60, True), (70, True)])


class _Capture:
    """A capture whose timestamps disagree with the frame numbers (a broken index)."""

    def get(self, prop):
        return {cv2.CAP_PROP_FPS: 30.0, cv2.CAP_PROP_POS_MSEC: 1000.0}[prop]

    def set(self, prop, value):
        return True

    def read(self):
        return True, np.zeros((4, 4, 3), np.uint8)


def test_a_seek_the_timestamps_do_not_confirm_is_refused(tmp_path, monkeypatch):
    import zf3d.io.video as video

    assert video.seek_exact(_Capture(), 30) is not None  # 1000 ms at 30 fps: frame 30
    assert video.seek_exact(_Capture(), 31) is None
    # refused: the source decodes from the first frame instead, and the frames are right
    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 30, (64, 48))
    for f in _numbered(40):
        out.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    out.release()
    monkeypatch.setattr(video, "SEEK_MIN_GAP", 10)
    monkeypatch.setattr(video, "seek_exact", lambda cap, f: (cap.read(), None)[1])
    assert [_index(f) for f in FrameSource(path).frames(25, 28)] == [25, 26, 27]


@pytest.mark.parametrize(
    "fourcc,ext,mode",
    [("mp4v", "mp4", "limited"), ("MJPG", "avi", "full"), ("FFV1", "avi", "bgr")],
)
def test_a_video_decodes_straight_to_grey_where_its_format_allows(tmp_path, fourcc, ext, mode):
    import zf3d.io.video as video

    # every grey level, moving: a wrong level table would be off by up to 16 levels
    ramp = np.tile(np.linspace(0, 255, 64), (48, 1))
    frames = [np.roll(ramp, 3 * i, axis=1).astype(np.uint8) for i in range(12)]
    path = tmp_path / f"v.{ext}"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 30, (64, 48))
    for f in frames:
        out.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    out.release()
    src = FrameSource(path)
    # yuv420p (MPEG-4) is limited-range luma, yuvj420p (MJPEG) full-range, FFV1 here BGRA
    assert src._luma == (None if mode == "bgr" else mode)
    assert pickle.loads(pickle.dumps(src))._luma == src._luma  # chunk workers read alike
    cap = cv2.VideoCapture(str(path))  # the reference: OpenCV's BGR, then grey
    reference = []
    while (got := cap.read())[0]:
        reference.append(cv2.cvtColor(got[1], cv2.COLOR_BGR2GRAY))
    cap.release()
    grey = list(src)
    assert len(grey) == len(reference) == 12
    for g, r in zip(grey, reference, strict=True):
        assert g.shape == (48, 64) and g.dtype == np.uint8
        assert int(cv2.absdiff(g, r).max()) <= video.LUMA_TOLERANCE
    assert np.array_equal(src.sample(3)[1], grey[6])  # the sample reads the same way


def _mpeg4(path, n: int = 120):
    """An MPEG-4 video as OpenCV writes it (a keyframe every 12 frames), moving ramps."""
    ramp = np.tile(np.linspace(0, 255, 64), (48, 1))
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 48))
    for i in range(n):
        out.write(cv2.cvtColor(np.roll(ramp, 3 * i, axis=1).astype(np.uint8), cv2.COLOR_GRAY2BGR))
    out.release()
    return path


def test_the_sample_decodes_from_keyframes_and_reads_the_same_frames(tmp_path, monkeypatch):
    import av

    import zf3d.io.video as video

    path = _mpeg4(tmp_path / "v.mp4")
    with av.open(str(path)) as container:
        pts, keys = video.packet_index(container)
    assert len(pts) == 120 and (np.diff(pts) > 0).all()
    assert keys[0] == 0 and len(keys) >= 5  # keyframes to seek to
    src = FrameSource(path)
    grey = list(src)
    planes = video.read_from_keyframes(path, [0, 5, 30, 61, 119])
    assert planes is not None and len(planes) == 5
    for i, plane in zip([0, 5, 30, 61, 119], planes, strict=True):
        assert np.array_equal(video.LIMITED_TO_FULL[plane], grey[i])
    # the sample is made of those planes (not OpenCV's fallback), windows included
    calls, read = [], video.read_from_keyframes

    def spy(*args):
        calls.append(read(*args))
        return calls[-1]

    monkeypatch.setattr(video, "read_from_keyframes", spy)
    for source, idx in ((src, [0, 30, 60, 89, 119]), (src.window(7, 100), [7, 53, 99])):
        sample = source.sample(len(idx))
        assert calls[-1] is not None
        assert all(np.array_equal(f, grey[i]) for f, i in zip(sample, idx, strict=True))
    # past the end: the frames there are
    monkeypatch.undo()
    assert len(video.read_from_keyframes(path, [0, 119, 500])) == 2


def test_frames_are_numbered_by_their_timestamps_rank_as_opencv_counts_them(tmp_path):
    """A timestamp gap (a dropped frame) must not shift the sample's frame numbers."""
    from fractions import Fraction

    import av

    import zf3d.io.video as video

    path = tmp_path / "gap.mp4"
    ramp = np.tile(np.linspace(0, 255, 64), (48, 1))
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.time_base = Fraction(1, 30)
        stream.codec_context.gop_size = 12
        for i in range(90):
            img = np.roll(ramp, 3 * i, axis=1).astype(np.uint8)
            frame = av.VideoFrame.from_ndarray(np.dstack([img] * 3), format="rgb24")
            frame = frame.reformat(format="yuv420p")
            frame.pts = i + (i >= 40)  # no frame at timestamp 40
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    src = FrameSource(path)
    grey = list(src)
    assert len(grey) == 90
    idx = [0, 20, 45, 60, 89]
    planes = video.read_from_keyframes(path, idx)
    assert planes is not None
    for i, plane in zip(idx, planes, strict=True):
        assert np.array_equal(video.LIMITED_TO_FULL[plane], grey[i])


class _Packet:
    def __init__(self, pts, key):
        self.pts, self.is_keyframe, self.size = pts, key, 100


class _Container:
    def __init__(self, packets):
        self.streams = type("S", (), {"video": [None]})()
        self._packets = packets

    def demux(self, stream):
        return iter(self._packets)


def test_the_packet_index_refuses_timestamps_that_are_no_frame_numbers():
    import zf3d.io.video as video

    # B-frames: packets in decode order; ranks are display order
    pts, keys = video.packet_index(_Container([_Packet(p, p == 0) for p in (0, 3, 1, 2, 6)]))
    assert pts.tolist() == [0, 1, 2, 3, 6] and keys.tolist() == [0]
    assert video.packet_index(_Container([_Packet(0, True), _Packet(0, False)])) is None
    assert video.packet_index(_Container([_Packet(0, True), _Packet(None, False)])) is None


def test_a_sample_spread_wider_than_the_seek_gap_seeks_with_opencv(tmp_path, monkeypatch):
    import zf3d.io.video as video

    src = FrameSource(_mpeg4(tmp_path / "v.mp4"))
    grey = list(src)
    read = []
    monkeypatch.setattr(video, "read_from_keyframes", lambda *a: read.append(a))
    src.sample(5)  # 120 frames, 5 samples: 30 apart, within SEEK_MIN_GAP
    assert len(read) == 1
    monkeypatch.setattr(video, "SEEK_MIN_GAP", 10)  # now wider: no keyframe index
    sample = src.sample(5)
    assert len(read) == 1
    expected = [grey[i] for i in (0, 30, 60, 89, 119)]
    assert all(np.array_equal(f, g) for f, g in zip(sample, expected, strict=True))

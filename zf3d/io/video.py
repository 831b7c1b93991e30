"""Frame sources: a video file or a folder of numbered images, read as grayscale."""

from __future__ import annotations

import contextlib
import copy
import logging
import threading
from collections.abc import Iterator
from pathlib import Path

import av
import cv2
import numpy as np

from zf3d.errors import Zf3dError
from zf3d.io.experiment import image_files
from zf3d.threads import prefetch

log = logging.getLogger(__name__)
FPS_TOLERANCE = 0.001  # relative: container rates of one camera model agree closer than this
HEADER_SLACK = 2  # frames a container header may overstate its video by (warning only)
HEADER_SLACK_FRACTION = 0.001  # ... or this fraction of them, if more
PREFETCH_FRAMES = 8  # frames decoded ahead in a thread (OpenCV releases the GIL)
SEEK_MIN_GAP = 250  # sample(), frames(): seek rather than decode through gaps longer than this
# Straight to grey: a luma plane read as the frame may differ from OpenCV's BGR -> grey of
# the same frame by rounding only (at most this many grey levels), else it is not used
LUMA_TOLERANCE = 2
# Video luma is mostly "limited range" (16-235); OpenCV's BGR conversion stretches it to
# 0-255, and so does this table, so thresholds mean the same on either path
LIMITED_TO_FULL = np.clip(np.round((np.arange(256) - 16) * 255 / 219), 0, 255).astype(np.uint8)
FULL_RANGE = np.arange(256, dtype=np.uint8)  # luma that is already 0-255 (e.g. yuvj420p)


class FrameSource:
    """Grayscale frames of a video file or an image folder, streamed (never all in memory).

    Parameters
    ----------
    path : Path
        A video file (anything OpenCV's FFmpeg backend reads) or a folder of images.

    Attributes
    ----------
    n_frames : int
        Number of frames.
    size : tuple of int
        ``(width, height)``, px.
    fps : float or None
        Frame rate of the video file (None for image folders).
    offset : int
        The file's frame that is this source's frame 0 (see :meth:`window`).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.fps: float | None = None
        self.offset = 0
        self._header_frames: int | None = None  # a video's frame count from its container
        self._arena: np.ndarray | None = None  # (h, w) uint8, 255 inside; see masked()
        self._luma: str | None = None  # a video decoded straight to grey: see _luma_range
        if self.path.is_dir():
            self._files = image_files(self.path)
            if not self._files:
                raise Zf3dError(f"{self.path}: no images (png, jpg, pgm, tif) in this folder")
            first = self._read_image(self._files[0])
            self.n_frames = len(self._files)
            self.size = (first.shape[1], first.shape[0])
        elif self.path.is_file():
            self._files = None
            if self.path.stat().st_size == 0:
                raise Zf3dError(f"{self.path}: empty file (0 bytes); copy the recording again")
            cap = cv2.VideoCapture(str(self.path))
            opened = cap.isOpened()
            ok, frame = cap.read() if opened else (False, None)
            if not ok:
                cap.release()
                what = (
                    "no frame decodes (truncated, or an unsupported codec)"
                    if opened
                    else ("not a video FFmpeg can open (another format, or damaged or truncated)")
                )
                raise Zf3dError(
                    f"{self.path}: {what}; copy it again, or re-encode it, e.g. "
                    "ffmpeg -i IN -c:v libx264 OUT.mp4"
                )
            fps = cap.get(cv2.CAP_PROP_FPS)
            self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            self.size = (frame.shape[1], frame.shape[0])
            self._luma = _luma_range(self.path, _grey(frame))
            log.debug("%s: luma range %s (None: decoded to BGR)", self.path, self._luma)
            # Container frame counts can be wrong; count by decoding when they look bad.
            if n <= 0:
                self.n_frames = np.iinfo(np.int64).max  # read to the end to count
                n = sum(1 for _ in self)
            self.n_frames = self._header_frames = n
        else:
            raise Zf3dError(f"{self.path}: video not found")

    def _read_image(self, path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise Zf3dError(f"{path}: not a readable image")
        return img

    def __len__(self) -> int:
        return self.n_frames

    def window(self, start: int, stop: int) -> FrameSource:
        """Frames ``start .. stop - 1`` as a source of their own, numbered from 0.

        For views whose recordings started at different times (``frame_offset`` in
        experiment.yaml): each view's window covers the same instants.
        """
        if not 0 <= start < stop <= self.n_frames:
            raise Zf3dError(
                f"{self.path}: frames {start}-{stop - 1} are outside its {self.n_frames} frames"
            )
        win = copy.copy(self)
        win.offset, win.n_frames = self.offset + start, stop - start
        return win

    def masked(self, polygon: np.ndarray) -> FrameSource:
        """The same frames with every pixel outside an arena polygon set to 0.

        Outside the arena the background is then 0 as well, so nothing there is ever
        foreground: reflections, the experimenter's hands or a neighbouring tank.

        Parameters
        ----------
        polygon : array_like, shape (k, 2)
            Arena outline ``(x, y)``, px, k >= 3, inside the image.

        Raises
        ------
        Zf3dError
            Fewer than 3 points, or points outside the image.
        """
        poly = np.asarray(polygon, dtype=np.float64)
        w, h = self.size
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            raise Zf3dError(
                f"{self.path}: arena: expected >= 3 points [x, y], got {poly.tolist()!r}"
            )
        outside = (poly[:, 0] < 0) | (poly[:, 0] > w) | (poly[:, 1] < 0) | (poly[:, 1] > h)
        if outside.any():
            raise Zf3dError(
                f"{self.path}: arena point {poly[outside][0].tolist()} lies outside the "
                f"{w}x{h} image; give the outline in the video's pixels"
            )
        mask = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(mask, [np.rint(poly).astype(np.int32)], 255)
        src = copy.copy(self)
        src._arena = mask
        return src

    def _mask(self, frame: np.ndarray) -> np.ndarray:
        return frame if self._arena is None else cv2.bitwise_and(frame, self._arena)

    def __iter__(self) -> Iterator[np.ndarray]:
        """Yield frames in order as (height, width) uint8 arrays."""
        return self.frames()

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield frames ``start .. stop - 1`` in order as (height, width) uint8 arrays.

        A video is sought to ``start`` when that is more than :data:`SEEK_MIN_GAP` frames
        in and the frame's timestamp confirms the frame number (constant frame rate;
        :func:`seek_exact`); otherwise it is decoded from the first frame (frames before
        ``start`` grabbed, not converted): exact frame numbers whatever the container. A
        chunk late in a long video then starts at once instead of decoding all the frames
        before it. Decoding runs in a thread, a few frames ahead (:func:`prefetch`).
        """
        return prefetch(self._frames(start, stop), PREFETCH_FRAMES)

    def _frames(self, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        stop = self.n_frames if stop is None else min(stop, self.n_frames)
        start, stop = start + self.offset, stop + self.offset  # frames of the file
        if self._files is not None:
            for f in self._files[start:stop]:
                img = self._read_image(f)
                if (img.shape[1], img.shape[0]) != self.size:
                    raise Zf3dError(
                        f"{f}: image size {img.shape[1]}x{img.shape[0]} differs from the "
                        f"first image's {self.size[0]}x{self.size[1]}"
                    )
                yield self._mask(img)
            return
        cap = self._capture()
        try:
            first = None
            if SEEK_MIN_GAP < start < stop:
                first = seek_exact(cap, start)
                if first is None:  # the refused seek may have moved the capture: reopen
                    cap.release()
                    cap = self._capture()
            if first is not None:
                yield self._mask(self._grey(first))
                start += 1
            else:
                for i in range(start):
                    if not cap.grab():
                        self._ended_early(i)
                        return
            for i in range(start, stop):
                ok, frame = cap.read()
                if not ok:
                    self._ended_early(i)
                    return
                yield self._mask(self._grey(frame))
        finally:
            cap.release()

    def _capture(self) -> cv2.VideoCapture:
        """The video opened for reading, decoding to grey where :func:`_luma_range` allows."""
        if self._luma is None:
            return cv2.VideoCapture(str(self.path))
        return _LumaCapture(self.path)

    def _grey(self, frame: np.ndarray) -> np.ndarray:
        """A frame read by :meth:`_capture` as (height, width) uint8 grey levels."""
        if self._luma is None:
            return _grey(frame)
        return frame if self._luma == "full" else cv2.LUT(frame, LIMITED_TO_FULL)

    def _ended_early(self, decoded: int) -> None:
        """Decoding stopped after ``decoded`` frames of the file, before its header's count.

        Headers may overstate by a frame or two (a warning); more is a truncated or damaged
        file, which would otherwise be tracked silently short (an error).
        """
        n = self._header_frames
        if n is None or decoded >= n:  # counting by decoding, or a header that understates
            return
        if n - decoded <= max(HEADER_SLACK, HEADER_SLACK_FRACTION * n):
            log.warning("%s: %d of the %d frames its header lists decode", self.path, decoded, n)
            return
        raise Zf3dError(
            f"{self.path}: only {decoded} of the {n} frames its header lists decode (truncated "
            "or damaged); copy it again, or re-encode it, e.g. ffmpeg -i IN -c:v libx264 "
            "OUT.mp4, which keeps the frames that decode"
        )

    def check_end(self) -> None:
        """Decode a frame near the end the header lists: a truncated file fails here (for
        ``zf3d check``) instead of after the whole video is tracked.

        Where the video cannot seek there, nothing is checked (tracking still finds it).

        Raises
        ------
        Zf3dError
            The frame the seek reached does not decode.
        """
        n = self._header_frames
        if self._files is not None or n is None:
            return
        target = max(0, n - 1 - int(max(HEADER_SLACK, HEADER_SLACK_FRACTION * n)))
        with _quiet_opencv():
            cap = cv2.VideoCapture(str(self.path))
            try:
                if not cap.set(cv2.CAP_PROP_POS_FRAMES, target):
                    return
                ok, _ = cap.read()
            finally:
                cap.release()
        if not ok:
            raise Zf3dError(
                f"{self.path}: frame {target} of the {n} frames its header lists does not "
                "decode (truncated or damaged); copy it again, or re-encode it, e.g. ffmpeg "
                "-i IN -c:v libx264 OUT.mp4, which keeps the frames that decode"
            )

    def sample(self, n: int) -> np.ndarray:
        """``n`` frames evenly spaced over the source, shape (n, height, width) uint8.

        Frames of a video closer together than :data:`SEEK_MIN_GAP` are decoded from the
        keyframe before each where that skips frames (:func:`read_from_keyframes`);
        farther apart, OpenCV seeks to each (its seek decodes from a keyframe at least 16
        frames before the target, too many for short gaps).
        """
        n = max(1, min(n, self.n_frames))
        wanted = np.linspace(0, self.n_frames - 1, n).round().astype(int) + self.offset
        wanted = set(wanted.tolist())
        if self._files is not None:
            return np.stack([self._mask(self._read_image(self._files[i])) for i in sorted(wanted)])
        # PyAV gives the luma plane, not OpenCV's BGR -> grey; its keyframe index reads
        # every packet, which a long video's widely spaced sample does not need
        if self._luma is not None and self.n_frames <= n * SEEK_MIN_GAP:
            planes = read_from_keyframes(self.path, sorted(wanted))
            if planes:
                return np.stack([self._mask(self._grey(f)) for f in planes])
        out = []
        cap = self._capture()
        try:
            pos = 0  # index of the next frame the capture returns
            for i in sorted(wanted):
                # a long gap: seek (to a nearby keyframe, then decode); any frame near i
                # serves a background estimate. A short one: grab without converting.
                if i - pos > SEEK_MIN_GAP and cap.set(cv2.CAP_PROP_POS_FRAMES, i):
                    pos = i
                while pos < i and cap.grab():
                    pos += 1
                ok, frame = cap.read()
                if not ok:
                    break
                pos += 1
                out.append(self._mask(self._grey(frame)))
        finally:
            cap.release()
        if not out:
            raise Zf3dError(f"{self.path}: no frames could be decoded")
        return np.stack(out)


def read_from_keyframes(path: Path, wanted: list[int]) -> list[np.ndarray] | None:
    """Luma planes of a video's frames ``wanted``, each decoded from the keyframe before it.

    PyAV seeks to exactly that keyframe (OpenCV's seek decodes from one at least 16 frames
    earlier), so a sample of frames closer together than :data:`SEEK_MIN_GAP` costs the
    frames from each one's keyframe, not every frame of the video: 60 frames of an 1800-frame
    MPEG-4 video with a keyframe every 12 took 1.0 s instead of 3.0. Where no keyframe lies
    past the frames already decoded, it decodes on (a video with keyframes 250 apart is
    decoded through, as before).

    Frames are numbered as OpenCV counts them, by the rank of their timestamp among all the
    video's packets (:func:`packet_index`), not by timestamp x frame rate: a dropped or
    irregular timestamp does not shift the numbers.

    Parameters
    ----------
    path : Path
        A video whose first plane is its luma (:func:`_luma_range` is not None).
    wanted : list of int
        Frame numbers in the file, ascending, no repeats.

    Returns
    -------
    list of ndarray, shape (height, width) uint8, or None
        The luma planes as OpenCV reads them with BGR conversion off, fewer if the video
        ends early. None where PyAV cannot vouch for them, and the caller reads with OpenCV:
        packets without or with repeated timestamps, a first frame that is not the first
        timestamp or differs from OpenCV's (checked bit for bit), a decoded timestamp
        that no packet has, frames decoded on that skip a number, or a seek that lands
        past the frame wanted (e.g. MPEG-TS).
    """
    try:
        with av.open(str(path)) as index, av.open(str(path)) as video:
            found = packet_index(index)
            stream = video.streams.video[0]
            stream.thread_type = "AUTO"  # FFmpeg's frame threads, as OpenCV's decoder
            frames = video.decode(stream)
            first = next(frames, None)
            if found is None or not _same_first_frame(path, first, int(found[0][0])):
                return None
            pts, keys = found

            def number(frame) -> int:
                k = int(np.searchsorted(pts, frame.pts)) if frame.pts is not None else -1
                return k if 0 <= k < len(pts) and pts[k] == frame.pts else -1

            pos, out = 1, []  # the next frame the decoder returns
            if wanted and wanted[0] == 0:
                out.append(_plane(first))
                wanted = wanted[1:]
            for i in wanted:
                k = np.searchsorted(keys, i, side="right") - 1
                if k >= 0 and keys[k] > pos:  # skip the frames before that keyframe
                    video.seek(int(pts[keys[k]]), stream=stream, backward=True)
                    frames, pos = video.decode(stream), int(keys[k])
                for f in frames:
                    got = number(f)
                    if got != pos:  # not the frame that comes next
                        return None
                    pos += 1
                    if got == i:
                        out.append(_plane(f))
                        break
                else:
                    return out  # the video ended
            return out
    except (av.error.FFmpegError, OSError, ValueError) as err:
        log.debug("%s: PyAV cannot read it (%s); OpenCV reads the sample", path, err)
        return None


def packet_index(container) -> tuple[np.ndarray, np.ndarray] | None:
    """A video's packet timestamps in order, and which frame numbers are keyframes.

    Reads the packets only (no decoding: about 0.02 s per 1800 frames). Frame ``k`` is the
    packet with the ``k``-th smallest timestamp, as OpenCV counts frames when every packet
    is one frame.

    Returns
    -------
    (pts, keys) or None
        ``pts``: (n,) int64, ascending; ``keys``: (k,) int64, frame numbers of keyframes.
        None where a packet has no timestamp or two share one (the rank is no frame
        number then).
    """
    stream = container.streams.video[0]
    packets = [(p.pts, p.is_keyframe) for p in container.demux(stream) if p.size > 0]
    if not packets or any(t is None for t, _ in packets):
        return None
    pts = np.array([t for t, _ in packets], np.int64)
    order = np.argsort(pts, kind="stable")
    pts = pts[order]
    if (np.diff(pts) <= 0).any():
        return None
    key = np.array([k for _, k in packets], bool)[order]
    return pts, np.flatnonzero(key)


def _same_first_frame(path: Path, first, first_pts: int) -> bool:
    """Whether ``first``, the first frame PyAV decoded, has the video's first timestamp and
    equals OpenCV's luma plane of frame 0."""
    if first is None or first.pts != first_pts:
        return False
    cap = _LumaCapture(path)
    try:
        ok, plane = cap.read()
    finally:
        cap.release()
    return bool(ok) and np.array_equal(_plane(first), plane)


def _plane(frame) -> np.ndarray:
    """A PyAV frame's first plane as (height, width) uint8 (a copy)."""
    plane = frame.planes[0]
    rows = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
    return rows[:, : plane.width].copy()


def _grey(frame: np.ndarray) -> np.ndarray:
    """A decoded frame as (height, width) uint8."""
    return frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


_QUIET = {"lock": threading.Lock(), "depth": 0, "level": None}


@contextlib.contextmanager
def _quiet_opencv():
    """OpenCV's warnings off (it warns that BGR conversion is off, each time it opens)."""
    # The level is the process's: it is restored only when the last of the threads reading
    # at once leaves (two views read in a prefetch thread while the main thread opens one).
    with _QUIET["lock"]:
        if _QUIET["depth"] == 0:
            _QUIET["level"] = cv2.utils.logging.getLogLevel()
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
        _QUIET["depth"] += 1
    try:
        yield
    finally:
        with _QUIET["lock"]:
            _QUIET["depth"] -= 1
            if _QUIET["depth"] == 0:
                cv2.utils.logging.setLogLevel(_QUIET["level"])


class _LumaCapture:
    """A ``cv2.VideoCapture`` with BGR conversion off, quiet about it.

    OpenCV warns when such a capture opens and once while it reads; both are the intended
    use here (:func:`_luma_range` checked the format), so both are silenced.
    """

    def __init__(self, path: Path) -> None:
        with _quiet_opencv():
            self._cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])

    def read(self):
        with _quiet_opencv():
            return self._cap.read()

    def __getattr__(self, name):  # grab, set, get, isOpened, release
        return getattr(self._cap, name)


def _luma_range(path: Path, grey: np.ndarray) -> str | None:
    """Whether a video can be decoded straight to grey, and its luma's range if so.

    OpenCV's FFmpeg backend converts every decoded frame from the codec's YUV to BGR, and
    the BGR image is then converted to grey: decoding alone runs 1.15-1.5 times faster
    without (synthetic 1280 x 1024 MPEG-4, fish100's H.264, idtracker.ai's AVI). With
    ``CAP_PROP_CONVERT_RGB`` off it returns the codec's own first plane, which for 8-bit
    YUV is the luma: the grey image, before the stretch to 0-255. Whether that
    holds is checked on the first frame, against ``grey`` (OpenCV's BGR -> grey of it):
    the plane must have its size, and equal it within :data:`LUMA_TOLERANCE` levels after
    :data:`LIMITED_TO_FULL` (limited range) or unchanged (full range).

    Parameters
    ----------
    path : Path
        The video file.
    grey : ndarray, shape (height, width), uint8
        Its first frame, decoded to BGR and converted to grey.

    Returns
    -------
    {"limited", "full"} or None
        The luma's range ("limited": grey = :data:`LIMITED_TO_FULL` of it), or None:
        decode to BGR (another pixel format, e.g. RGB, 10-bit or palette video).
    """
    cap = _LumaCapture(path)
    try:
        ok, plane = cap.read() if cap.isOpened() else (False, None)
    finally:
        cap.release()
    if not ok or plane.shape != grey.shape or plane.dtype != np.uint8:
        return None
    for name, table in (("limited", LIMITED_TO_FULL), ("full", FULL_RANGE)):
        if int(cv2.absdiff(cv2.LUT(plane, table), grey).max()) <= LUMA_TOLERANCE:
            return name
    return None


def seek_exact(cap, frame: int) -> np.ndarray | None:
    """Seek ``cap`` to ``frame`` and read it, if its timestamp confirms the frame number.

    Parameters
    ----------
    cap : cv2.VideoCapture
        An open capture (any position).
    frame : int
        Frame number in the file (>= 0).

    Returns
    -------
    ndarray or None
        The frame as decoded (the capture then stands at ``frame + 1``), or None where the
        seek failed or the decoded frame's timestamp times the frame rate is not ``frame``
        (variable frame rate, a broken index): the caller decodes from the start instead.
        (OpenCV's seeks were exact on the synthetic MP4s, fish100's MP4 and idtracker.ai's
        AVI: every sought frame equal to the decoded one.)
    """
    fps = cap.get(cv2.CAP_PROP_FPS)
    if not fps > 0 or not cap.set(cv2.CAP_PROP_POS_FRAMES, frame):
        return None
    ok, img = cap.read()
    if not ok or round(cap.get(cv2.CAP_PROP_POS_MSEC) * fps / 1000.0) != frame:
        return None
    return img


def view_sources(exp) -> dict[str, FrameSource]:
    """The video of every view, as a frame source over the instants all views share.

    ``frame_offset: {VIEW: N}`` in experiment.yaml says that frame N of VIEW's video is the
    experiment's frame 0 (its camera started N frames early); the views are then tracked
    over the frames they have in common. Without offsets the videos must be synchronised:
    same frame count and rate.

    Parameters
    ----------
    exp : zf3d.io.experiment.Experiment

    Returns
    -------
    dict
        View name -> :class:`FrameSource` window (frame 0 = the experiment's), for the views
        with a video.

    Raises
    ------
    Zf3dError
        Views of different frame rates, of different lengths without offsets, or a bad
        ``frame_offset``.
    """
    yml = exp.root / "experiment.yaml"
    srcs = {v: FrameSource(exp.video(v)) for v in exp.views if exp.video(v) is not None}
    offsets = {v: 0 for v in srcs} | dict(exp.config.get("frame_offset") or {})
    for v, o in offsets.items():
        if v not in srcs:
            have = ", ".join(srcs) or "none"
            raise Zf3dError(
                f"{yml}: frame_offset names {v!r}, not a view with a video ({have}); "
                "remove it or fix the name"
            )
        if not 0 <= o < srcs[v].n_frames:
            raise Zf3dError(
                f"{yml}: frame_offset {v}: {o} is outside the video's {srcs[v].n_frames} "
                f"frames ({srcs[v].path})"
            )
    rates = [s.fps for s in srcs.values() if s.fps]
    if rates and max(rates) > min(rates) * (1 + FPS_TOLERANCE):
        desc = ", ".join(f"{s.path.name}: {s.fps:g}" for s in srcs.values() if s.fps)
        raise Zf3dError(
            f"{exp.root / 'videos'}: views have different frame rates ({desc} frames/s); "
            "record the views at one frame rate, or resample one, e.g. ffmpeg -i IN -r 30 OUT"
        )
    lengths = {v: s.n_frames - offsets[v] for v, s in srcs.items()}
    if len(set(lengths.values())) > 1 and not any(offsets.values()):
        desc = ", ".join(f"{s.path.name}: {s.n_frames}" for s in srcs.values())
        raise Zf3dError(
            f"{exp.root / 'videos'}: views have different frame counts ({desc}); the views "
            "must be synchronised recordings, or give the known offset in experiment.yaml, "
            "e.g. frame_offset: {front: 12}"
        )
    n = min(lengths.values(), default=0)
    if len(set(lengths.values())) > 1:
        log.info("views with frame offsets %s: the %d frames they share", offsets, n)
    return {v: s.window(offsets[v], offsets[v] + n) for v, s in srcs.items()}

"""Label images kept for two passes over a recording: forward as they come, then backward.

:func:`zf3d.track3d.track` runs its filters forward and backward in time. A background
thread detects every frame once into a :class:`LabelStore`; the forward filter follows it
frame by frame, and the backward filter starts from the last frame as soon as every frame
is in, so the two filters run side by side on two cores. The label images are kept
compressed (zlib, about 3 kB per 640 x 512 view with 10 fish) in an anonymous temporary
file, so memory stays flat however long the recording is; the file is gone when the
store is closed.
"""

from __future__ import annotations

import tempfile
import threading
import zlib
from collections.abc import Iterable, Iterator

import numpy as np


class LabelStore:
    """Per frame, every view's label image, written once and read in either order.

    Use as a context manager: :meth:`fill` detects in a background thread,
    :meth:`forward` and :meth:`reverse` read (``int32`` arrays), :meth:`close` stops the
    thread and removes the file.

    Parameters
    ----------
    directory : str, optional
        Where the temporary file goes (default: the system's, ``TMPDIR``).
    """

    def __init__(self, directory: str | None = None) -> None:
        self._file = tempfile.TemporaryFile(dir=directory)
        self._io = threading.Lock()  # one file position for the writer and the readers
        self._more = threading.Condition()
        # per frame: (offset, [(n_bytes, dtype, shape) per view])
        self._index: list[tuple[int, list[tuple[int, str, tuple[int, ...]]]]] = []
        self._complete = False
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __len__(self) -> int:
        return len(self._index)

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stop(self) -> None:
        """Stop the filling thread after its current frame, and the readers."""
        self._stop.set()

    def close(self) -> None:
        """Stop the filling thread and remove the file (join the readers' threads first)."""
        self.stop()
        if self._thread is not None:
            self._thread.join()
        self._file.close()

    def add(self, labels: list[np.ndarray]) -> None:
        """Keep one frame's label images (one per view, non-negative integers)."""
        parts, blobs = [], []
        for lab in labels:
            lab = np.asarray(lab)
            # few blobs per frame: one byte per pixel almost always suffices
            dtype = np.uint8 if lab.size == 0 or lab.max() < 256 else np.int32
            data = zlib.compress(np.ascontiguousarray(lab, dtype).tobytes(), 1)
            blobs.append(data)
            parts.append((len(data), np.dtype(dtype).str, lab.shape))
        with self._io:
            offset = self._file.seek(0, 2)
            for data in blobs:
                self._file.write(data)
        with self._more:
            self._index.append((offset, parts))
            self._more.notify_all()

    def fill(self, frames: Iterable[list[np.ndarray]]) -> None:
        """Add every item of ``frames`` in a background thread; its errors reach the readers."""

        def work() -> None:
            try:
                for labels in frames:
                    if self._stop.is_set():
                        break
                    self.add(labels)
            except BaseException as exc:  # handed to the readers
                self._error = exc
            finally:
                close = getattr(frames, "close", None)
                if close is not None:
                    close()
                with self._more:
                    self._complete = True
                    self._more.notify_all()

        self._thread = threading.Thread(target=work, name="zf3d-labels", daemon=True)
        self._thread.start()

    def _get(self, i: int) -> list[np.ndarray]:
        offset, parts = self._index[i]
        with self._io:
            self._file.seek(offset)
            raw = [self._file.read(n) for n, _, _ in parts]
        return [
            np.frombuffer(zlib.decompress(r), dtype).reshape(shape).astype(np.int32)
            for r, (_, dtype, shape) in zip(raw, parts, strict=True)
        ]

    def _wait_for(self, i: int) -> bool:
        """Block until frame ``i`` is in (True) or the filling is over without it (False)."""
        with self._more:
            while len(self._index) <= i and not self._complete:
                self._more.wait(0.1)
            if self._error is not None:
                raise self._error
            return len(self._index) > i

    def forward(self) -> Iterator[list[np.ndarray]]:
        """The frames in order, each as soon as it is in: a list of ``(h, w)`` int32 arrays."""
        i = 0
        while not self._stop.is_set() and self._wait_for(i):
            yield self._get(i)
            i += 1

    def wait(self) -> int:
        """Block until every frame is in; the number of frames."""
        self._wait_for(np.iinfo(np.int64).max)
        return len(self._index)

    def reverse(self) -> Iterator[list[np.ndarray]]:
        """Every frame, last first (after the filling is over); stops when closed."""
        for i in range(self.wait() - 1, -1, -1):
            if self._stop.is_set():
                return
            yield self._get(i)

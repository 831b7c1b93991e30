"""Label images kept for a second pass over a recording, newest first.

:func:`zf3d.track3d.track` runs its filters forward and then backward in time; the
backward pass reads the label images the forward pass detected instead of decoding and
detecting the videos again. They are kept compressed (zlib, about 3 kB per 640 x 512
view with 10 fish) in an anonymous temporary file, so memory stays flat however long
the recording is; the file is gone when the store is closed.
"""

from __future__ import annotations

import tempfile
import zlib
from collections.abc import Iterable, Iterator

import numpy as np


class LabelStore:
    """Per frame, every view's label image, written once and read back in reverse.

    Use as a context manager; :meth:`record` passes the frames through while it keeps
    them, :meth:`reverse` yields them last frame first, as ``int32`` arrays.
    """

    def __init__(self, directory: str | None = None) -> None:
        self._file = tempfile.TemporaryFile(dir=directory)
        # per frame: (offset, [(n_bytes, dtype, shape) per view])
        self._index: list[tuple[int, list[tuple[int, str, tuple[int, ...]]]]] = []

    def __len__(self) -> int:
        return len(self._index)

    def __enter__(self) -> LabelStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    def add(self, labels: list[np.ndarray]) -> None:
        """Keep one frame's label images (one per view, non-negative integers)."""
        offset = self._file.seek(0, 2)
        parts = []
        for lab in labels:
            lab = np.asarray(lab)
            # few blobs per frame: one byte per pixel almost always suffices
            dtype = np.uint8 if lab.size == 0 or lab.max() < 256 else np.int32
            data = zlib.compress(np.ascontiguousarray(lab, dtype).tobytes(), 1)
            self._file.write(data)
            parts.append((len(data), np.dtype(dtype).str, lab.shape))
        self._index.append((offset, parts))

    def record(self, frames: Iterable[list[np.ndarray]]) -> Iterator[list[np.ndarray]]:
        """Yield ``frames`` unchanged, keeping each."""
        for labels in frames:
            self.add(labels)
            yield labels

    def reverse(self) -> Iterator[list[np.ndarray]]:
        """The kept frames, last first: per frame a list of ``(h, w)`` int32 arrays."""
        for offset, parts in reversed(self._index):
            self._file.seek(offset)
            labels = []
            for n, dtype, shape in parts:
                raw = zlib.decompress(self._file.read(n))
                labels.append(np.frombuffer(raw, dtype).reshape(shape).astype(np.int32))
            yield labels

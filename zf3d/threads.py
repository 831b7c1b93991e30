"""Run an iterator ahead of its consumer: in a background thread, or in a child process."""

from __future__ import annotations

import itertools
import pickle
import queue
import struct
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from typing import TypeVar

from zf3d.errors import Zf3dError

T = TypeVar("T")


def prefetch(items: Iterator[T], depth: int) -> Iterator[T]:
    """Run an iterator in a background thread, up to ``depth`` items ahead.

    Its work (decoding frames, detecting blobs) then overlaps the caller's on a second
    core, where it releases the GIL (OpenCV, large numpy operations, numba ``nogil``). The
    items come in the iterator's order; its exceptions are re-raised in the caller; closing
    the returned generator stops the thread and closes the iterator.
    """
    q: queue.Queue = queue.Queue(maxsize=max(int(depth), 1))
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(done)
        except BaseException as exc:  # handed to the consumer
            put(exc)
        finally:
            close = getattr(items, "close", None)
            if close is not None:
                close()

    thread = threading.Thread(target=work, name="zf3d-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def _write(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack("<Q", len(data)))
    stream.write(data)
    stream.flush()


def _read(stream):
    head = stream.read(8)
    if len(head) < 8:
        raise EOFError
    (n,) = struct.unpack("<Q", head)
    data = stream.read(n)
    if len(data) < n:  # the writer died mid-item
        raise EOFError
    return pickle.loads(data)


def _serve() -> None:
    """Child process of :func:`prefetch_process`: read the caller's ``sys.path`` and
    ``(func, args)`` from stdin, write
    ``("item", x)`` for every item of ``func(*args)``, then ``("done", None)`` or
    ``("error", exc)``, to stdout."""
    out = sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing else may write to the channel
    sys.path[:] = _read(sys.stdin.buffer)  # the caller's: its modules import here too
    func, args = _read(sys.stdin.buffer)
    try:
        for item in func(*args):
            _write(out, ("item", item))
        _write(out, ("done", None))
    except BrokenPipeError:  # the consumer stopped early
        return
    except BaseException as exc:  # handed to the consumer
        try:
            _write(out, ("error", exc))
        except Exception:  # an exception that does not pickle
            _write(out, ("error", Zf3dError(f"{type(exc).__name__}: {exc}")))


def prefetch_process(func: Callable[..., Iterator[T]], args: tuple, depth: int) -> Iterator[T]:
    """Run ``func(*args)`` (a generator function) in a child process, up to ``depth`` items
    ahead of the caller.

    Unlike :func:`prefetch`, the work shares no interpreter lock with the caller: reading
    and detecting frames in a child process while the filter runs in the parent made
    track2d about 9 % faster, with 1-2 ms less CPU per frame (docs/benchmarks.md). The
    child is a fresh interpreter (``python -c``; the module-level ``func``, its ``args``
    and the items are pickled through a pipe): safe whatever threads the caller runs, and
    no ``if __name__ == "__main__"`` needed in the caller's script. The items should be
    small. The child's exceptions are re-raised in the caller; closing the returned
    generator stops the child.
    """
    proc = subprocess.Popen(
        [sys.executable, "-c", "from zf3d.threads import _serve; _serve()"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
    )
    _write(proc.stdin, list(sys.path))
    _write(proc.stdin, (func, args))
    proc.stdin.close()
    # a thread reads ahead of the consumer (the pipe alone holds less than one item)
    items = (_read_item(proc.stdout) for _ in itertools.count())
    try:
        for kind, item in prefetch(itertools.takewhile(lambda ki: ki[0] != "done", items), depth):
            if kind == "error":
                raise item
            yield item
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        proc.stdout.close()


def _read_item(stream) -> tuple:
    try:
        return _read(stream)
    except EOFError:
        raise Zf3dError(
            "prefetch_process: the child process ended before its last item (see its error above)"
        ) from None

"""zf3d.threads: an iterator run ahead in a background thread or a child process."""

import threading

import pytest

from zf3d.errors import Zf3dError
from zf3d.threads import prefetch, prefetch_process


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "zf3d-prefetch"]


def test_items_come_in_order_and_all_of_them():
    assert list(prefetch(iter(range(1000)), depth=3)) == list(range(1000))
    assert list(prefetch(iter([]), depth=3)) == []
    assert not _prefetch_threads()


def test_an_exception_of_the_iterator_reaches_the_consumer_after_the_items_before_it():
    def items():
        yield 1
        yield 2
        raise ValueError("frame 2: broken")

    got = []
    with pytest.raises(ValueError, match="frame 2: broken"):
        for x in prefetch(items(), depth=8):
            got.append(x)
    assert got == [1, 2]
    assert not _prefetch_threads()


def test_closing_early_stops_the_thread_and_closes_the_iterator():
    closed = threading.Event()
    produced = []

    def items():
        try:
            for i in range(10**9):
                produced.append(i)
                yield i
        finally:
            closed.set()

    gen = prefetch(items(), depth=2)
    assert [next(gen) for _ in range(5)] == [0, 1, 2, 3, 4]
    gen.close()
    assert closed.is_set(), "the source iterator was not closed"
    assert not _prefetch_threads()
    # it ran at most the queue's depth (+ the item in hand) ahead of the consumer
    assert len(produced) <= 5 + 2 + 2


def _squares(n, fail_at=None):
    """Module-level, so the child process can import it."""
    for i in range(n):
        if i == fail_at:
            raise ValueError(f"bad item {i}")
        yield i * i


def test_a_child_process_gives_every_item_in_order():
    assert list(prefetch_process(_squares, (50,), 4)) == [i * i for i in range(50)]


def test_the_child_process_error_reaches_the_consumer_after_the_items_before_it():
    got = []
    with pytest.raises(ValueError, match="bad item 3"):
        for x in prefetch_process(_squares, (10, 3), 2):
            got.append(x)
    assert got == [0, 1, 4]


def test_closing_early_stops_the_child_process(monkeypatch):
    import subprocess

    procs = []
    popen = subprocess.Popen

    def spy(*a, **k):
        procs.append(popen(*a, **k))
        return procs[-1]

    monkeypatch.setattr(subprocess, "Popen", spy)
    gen = prefetch_process(_squares, (10**9,), 2)
    assert [next(gen) for _ in range(3)] == [0, 1, 4]
    gen.close()
    assert procs and procs[0].poll() is not None, "the child still runs"


def test_a_child_that_dies_is_an_error_not_a_hang():
    with pytest.raises(Zf3dError, match="ended before its last item"):
        list(prefetch_process(_exit_child, (), 2))


def _exit_child():
    import os

    yield 1
    os._exit(3)

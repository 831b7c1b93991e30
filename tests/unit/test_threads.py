"""zf3d.threads.prefetch: an iterator run ahead in a background thread."""

import threading

import pytest

from zf3d.threads import prefetch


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

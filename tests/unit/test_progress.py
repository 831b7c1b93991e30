import logging

import cv2

from zf3d.io.video import _quiet_opencv
from zf3d.progress import progress


def test_progress_yields_every_item_and_logs_the_count(caplog):
    log = logging.getLogger("zf3d.test")
    with caplog.at_level(logging.INFO, logger="zf3d.test"):
        got = list(progress(range(5), 5, "work", log, every_s=0.0))
    assert got == [0, 1, 2, 3, 4]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 5 and lines[-1].startswith("work: 5 / 5 frames (100 %)"), lines


def test_progress_logs_nothing_within_the_interval(caplog):
    log = logging.getLogger("zf3d.test")
    with caplog.at_level(logging.INFO, logger="zf3d.test"):
        assert list(progress(iter("abc"), None, "work", log, every_s=3600.0)) == ["a", "b", "c"]
    assert not caplog.records


def test_opencv_stays_quiet_until_the_last_overlapping_reader_leaves():
    before = cv2.utils.logging.getLogLevel()
    quiet = cv2.utils.logging.LOG_LEVEL_ERROR
    a, b = _quiet_opencv(), _quiet_opencv()
    a.__enter__()
    b.__enter__()  # a second reader (another thread) starts while the first reads
    a.__exit__(None, None, None)  # the first leaves: the second still reads quietly
    assert cv2.utils.logging.getLogLevel() == quiet
    b.__exit__(None, None, None)
    assert cv2.utils.logging.getLogLevel() == before

"""Progress of long loops: a tqdm bar on the console and a line in the log now and then.

A rule's log file (``--log``) gets no tqdm bar; without these lines it would say nothing
for the hour a long recording takes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")

LOG_EVERY_S = 60.0  # a progress line in the log at most this often, s


def progress(
    items: Iterable[T],
    total: int | None,
    desc: str,
    logger: logging.Logger,
    unit: str = "frame",
    every_s: float = LOG_EVERY_S,
) -> Iterator[T]:
    """Iterate ``items`` with a tqdm bar, logging ``desc: k / total unit`` every ``every_s``.

    Parameters
    ----------
    items : iterable
    total : int or None
        Number of items, if known (for the bar and the share done).
    desc : str
        What is being done (``track3d``).
    logger : logging.Logger
        Where the progress lines go (INFO).
    unit : str
    every_s : float
        Seconds between two progress lines.

    Yields
    ------
    The items of ``items``, in order.
    """
    t0 = last = time.perf_counter()
    k = 0
    for k, item in enumerate(tqdm(items, total=total, desc=desc, unit=unit, disable=None), 1):
        yield item
        now = time.perf_counter()
        if now - last >= every_s:
            last = now
            share = f" ({100.0 * k / total:.0f} %)" if total else ""
            logger.info(
                "%s: %d / %s %ss%s, %.1f %ss/s",
                desc,
                k,
                total if total else "?",
                unit,
                share,
                k / (now - t0),
                unit,
            )

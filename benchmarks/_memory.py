"""Peak resident memory of a benchmark's whole process tree (DataLoader and build workers included),
shared by the benchmark scripts (`python benchmarks/<name>.py` puts this folder on sys.path)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator


def tree_rss() -> int:
    """Resident bytes of this process and all its descendants."""
    import psutil

    me = psutil.Process()
    total = 0
    for p in [me, *me.children(recursive=True)]:
        with contextlib.suppress(psutil.Error):
            total += p.memory_info().rss
    return total


@contextlib.contextmanager
def peak_memory(every_s: float = 0.1) -> Iterator[list[int]]:
    """Samples the process tree's RSS every ``every_s``; yields a one-element list holding the peak."""
    peak, stop = [tree_rss()], threading.Event()

    def watch() -> None:
        while not stop.wait(every_s):
            peak[0] = max(peak[0], tree_rss())

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    try:
        yield peak
    finally:
        stop.set()
        thread.join()

"""Local worker processes that start clean: the ``forkserver`` context with one compute thread.

Every local parallel stage (SUMO generation in the demo, the feature cache, closed-loop
evaluation, experiment cells) runs its workers from multiprocessing's ``forkserver``: no torch or
numba state and no threads are inherited from the parent. numpy's OpenBLAS fixes its thread count
when it loads, in the server, and every worker forked from it inherits that, so the server is
started with ``OMP/MKL/OPENBLAS_NUM_THREADS=1``: with a multi-threaded BLAS in each of two workers
on two cores, the pool ran slower than one process. Workers open no network listener.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from typing import Any

ONE_THREAD = dict.fromkeys(("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"), "1")


def forkserver_context(preload: Sequence[str] = ()) -> Any:
    """multiprocessing's ``forkserver`` context, its server started (once per process) with one
    thread in its environment and ``preload`` imported (modules without torch or numba). A server
    that another pool of this process started first is used as it is."""
    import multiprocessing as mp
    from multiprocessing import forkserver

    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["__main__", *preload])
    saved = {k: os.environ.get(k) for k in ONE_THREAD}
    os.environ.update(ONE_THREAD)
    try:
        forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return ctx


def worker_init() -> None:
    """One compute thread for what the worker loads later; a torch already loaded is set directly."""
    os.environ.update(ONE_THREAD)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


__all__ = ["ONE_THREAD", "forkserver_context", "worker_init"]

"""Process-parallel map with a progress bar, shared by preprocessing and the data generators."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")
R = TypeVar("R")


#: How often a worker checks that the process that started it is still there (:func:`_exit_with_parent`).
PARENT_POLL_S = 0.5


def _exit_with_parent(parent_pid: int) -> None:
    """A worker's initializer: end the worker once ``parent_pid``, the process whose pool it is in, is gone.

    A parent killed with SIGKILL (or by the OOM killer) runs no cleanup, and its idle workers waited on their task
    queue for ever, as orphans holding their memory, and busy ones went on writing the parent's outputs. A thread
    polls the worker's parent id (it changes when the parent dies, on every POSIX system and in containers alike)
    and ends the process; what it was writing is a temporary file that the next run removes
    (:func:`datamodules.scene.remove_stale_temp_files`).
    """

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def default_workers() -> int:
    return os.cpu_count() or 1


def parallel_map(
    function: Callable[[T], R],
    items: Sequence[T],
    *,
    num_workers: int | None = None,
    desc: str = "",
    progress: bool = True,
    chunksize: int | None = None,
) -> Iterator[R]:
    """``map(function, items)`` over ``num_workers`` processes (all cores by default), in order, with a bar.

    The first exception a worker raises (it must pickle) is raised here, and the items not yet started are
    cancelled. Workers are spawned, not forked: the caller may hold torch's or polars' thread pools, whose locks a forked
    child inherits in whatever state they were, and can then wait on forever. They end with the caller, even one
    killed with SIGKILL (:func:`_exit_with_parent`).
    """
    workers = min(num_workers if num_workers is not None else default_workers(), len(items))
    bar = tqdm(total=len(items), desc=desc, disable=not progress)
    try:
        if workers <= 1:
            for item in items:
                yield function(item)
                bar.update(1)
            return
        chunk = chunksize or max(1, min(16, len(items) // (4 * workers)))
        context = multiprocessing.get_context("spawn")
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_exit_with_parent, initargs=(os.getpid(),)
        )
        try:
            for result in pool.map(function, items, chunksize=chunk):
                yield result
                bar.update(1)
        except BaseException:
            # The first failure stops the run now: the queued items are dropped, not worked through first.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    finally:
        bar.close()

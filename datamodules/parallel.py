"""Process-parallel map with a progress bar, shared by preprocessing and the data generators."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")
R = TypeVar("R")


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
    child inherits in whatever state they were, and can then wait on forever.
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
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context)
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

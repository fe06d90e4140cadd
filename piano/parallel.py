"""Independent pieces of one request's numpy/scipy work on a few threads.

scipy.ndimage's distance transforms, resampling and interpolation release the GIL, so the parts of one hand
(its fine bone maps, its per-part distance fields) can use the cores onnxruntime leaves idle between its calls.
The results come back in the input order, so the output is the same as a plain loop's.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_THREADS = 4
"""At most this many threads per call: the pieces of one hand are few, and a busy service runs several jobs."""


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, as a container's limit sets it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def thread_map(fn: Callable[[T], R], items: Iterable[T], threads: int | None = None) -> list[R]:
    """``[fn(x) for x in items]``, on up to ``threads`` threads (default: :func:`available_cores`, at most
    :data:`MAX_THREADS`); a plain loop for one item or one thread. The first exception raised is re-raised."""
    todo = list(items)
    n = min(len(todo), threads if threads is not None else min(available_cores(), MAX_THREADS))
    if n <= 1:
        return [fn(x) for x in todo]
    with ThreadPoolExecutor(n, thread_name_prefix="piano-part") as pool:
        return list(pool.map(fn, todo))

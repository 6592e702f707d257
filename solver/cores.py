"""Independent compiled calls on every core at once: a restart's closed loops and polishes
(``solver.rollout.alternatives``, ``solver.polish``), each one numba call that releases the
GIL."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

_THREADS = ThreadPoolExecutor(max_workers=os.cpu_count() or 1, thread_name_prefix="sphere-dp")


def each(function: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[function(item) for item in items]``, in order, the calls spread over the cores (in
    this thread where there is one item: a hand-off costs more than a table plan's polish)."""
    if len(items) <= 1:
        return [function(item) for item in items]
    return list(_THREADS.map(function, items))

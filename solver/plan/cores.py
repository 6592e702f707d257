"""Independent compiled calls on every core at once: a restart's closed loops and polishes
(``solver.plan.rollout.alternatives``, ``solver.nlp.polish``), each one numba call that releases
the GIL."""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

CORES = os.cpu_count() or 1
_HELPERS = ThreadPoolExecutor(max_workers=max(CORES - 1, 1), thread_name_prefix="sphere-dp")


def each(
    function: Callable[[T], R], items: Sequence[T], deadline: float | None = None
) -> list[R | None]:
    """``[function(item) for item in items]``, in order, the calls spread over the cores: the
    caller and up to CORES - 1 helper threads each take the next item not yet taken until none
    is left (no hand-off per item, and the caller works too, unlike a thread pool's ``map``).
    An item not begun by ``deadline`` (``time.monotonic()``; None: none) is not run: None in
    its place. The caller waits only for items a helper has begun, so a call from within a
    helper cannot deadlock; the first exception an item raised is raised once all are done."""
    results: list[R | None] = [None] * len(items)
    if len(items) <= 1:
        for i, item in enumerate(items):
            if deadline is None or time.monotonic() < deadline:
                results[i] = function(item)
        return results
    errors: list[BaseException] = []
    lock = threading.Lock()
    done = threading.Event()
    taken = finished = 0

    def work() -> None:
        nonlocal taken, finished
        while True:
            with lock:
                i = taken
                taken += 1
            if i >= len(items):
                return
            try:
                if deadline is None or time.monotonic() < deadline:
                    results[i] = function(items[i])
            except BaseException as error:  # noqa: BLE001 - raised in the caller
                errors.append(error)
            with lock:
                finished += 1
                if finished == len(items):
                    done.set()

    for _ in range(min(CORES, len(items)) - 1):
        _HELPERS.submit(work)
    work()
    done.wait()
    if errors:
        raise errors[0]
    return results

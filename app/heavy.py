"""Heavy requests off the event loop, a bounded number at once per worker (load shedding)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any, TypeVar

from starlette.concurrency import run_in_threadpool

T = TypeVar("T")
# A workspace batch of at most this many states (~1 ms) is answered on the event loop.
INLINE_BATCH = 16


class Overloaded(Exception):
    """The worker already runs or queues its limit of heavy requests: a 503 with Retry-After."""

    def __init__(self, limit: int) -> None:
        super().__init__(limit)
        self.limit = limit


class HeavyWork:
    """``compute(heavy, function, *args)``: ``function(*args)``, in the thread pool when
    ``heavy``, else on the event loop; at most ``limit`` heavy calls admitted at once per worker
    and past that ``Overloaded`` at once (load shedding: a client would rather retry than wait
    behind dozens of plans of up to a second each); of those, ``threads`` run at once and the
    others wait their turn on the loop, not in a thread (more threads than cores add no
    throughput, and each one holding the GIL in Python code delays the event loop), and one
    that has waited ``max_wait_s`` for its turn is ``Overloaded`` too.

    Heavy is a request to a relative table (a closed-loop rollout per candidate frame, then
    rollouts or the polish: tens of milliseconds), a batch of more than ``INLINE_BATCH`` states, a
    polish (``refined`` controls, polished paths: tens of milliseconds to a second), or a path's
    rollouts (a rescue: tens of milliseconds): on the loop they would stall every other
    request of this worker; the numba entry points release the GIL, so they also run beside
    them. The rest (a workspace control ~20 µs, a path under the feedback rule ~1 ms) stays on
    the loop: a hand-off to a thread and back costs more than such a request, and under load
    the threads' contention for the GIL costs throughput (docs/benchmarks.md, "Service";
    benchmarks/load.py). The count lives on the event loop's thread: no lock.
    """

    def __init__(self, limit: int, threads: int, max_wait_s: float) -> None:
        self.limit = limit
        self.max_wait_s = max_wait_s
        self.admitted = 0
        self.threads = asyncio.Semaphore(threads)

    async def compute(self, heavy: bool, function: Callable[..., T], *args: Any) -> T:
        if not heavy:
            return function(*args)
        if self.admitted >= self.limit:
            raise Overloaded(self.limit)
        self.admitted += 1
        try:
            try:
                async with asyncio.timeout(self.max_wait_s):
                    await self.threads.acquire()
            except TimeoutError:
                raise Overloaded(self.limit) from None
            try:
                return await run_in_threadpool(function, *args)
            finally:
                self.threads.release()
        finally:
            self.admitted -= 1

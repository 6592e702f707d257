"""The process a table built on request runs in (``app.jobs``): ``python -m solver``'s command
line (its arguments), on Linux's ``SCHED_IDLE`` so that the serving workers keep the cores, and
stopped by SIGTERM (on which a build removes its temporary file) when the worker that started
it dies. Set here, after the exec, rather than in the parent between fork and exec, which is
unsafe in a process with threads."""

from __future__ import annotations

import ctypes
import os
import signal
import sys

from app.jobs import PARENT_ENV
from solver.cli import main

_PR_SET_PDEATHSIG = 1


def _tie_to_parent() -> None:
    """SIGTERM when the parent dies; an exit now if it already has (then the child's parent is
    no longer the pid it was started by)."""
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(os.environ.get(PARENT_ENV, os.getppid())):
        sys.exit("the service that started this build has stopped")


def _yield_the_cores() -> None:
    """``SCHED_IDLE``: the build (its threads, made after this) runs only on cores nothing else
    wants, and a serving worker that wakes takes a core from it at once."""
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


if __name__ == "__main__":
    _yield_the_cores()
    _tie_to_parent()
    sys.exit(main(sys.argv[1:]))

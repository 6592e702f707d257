"""A one-line progress bar for builds on stderr: stage k/N, evaluation rate, ETA."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class StageProgress:
    """Callable ``(done, total)`` for ``solver.dp.backup.solve``, given each stage's evaluations in
    the order they are solved (``solver.dp.table.stage_evaluations``); silent for builds under a
    moment.

    On a terminal the bar redraws in place (unless ``redraw`` is False: builds at once);
    elsewhere (logs, CI) each update is one line.
    """

    def __init__(
        self,
        label: str,
        stage_evaluations: list[int],
        stream: TextIO = sys.stderr,
        delay_s: float = 0.5,
        width: int = 24,
        redraw: bool | None = None,
    ) -> None:
        self.label = label
        self.stage_evaluations = stage_evaluations
        self.stream = stream
        self.delay_s = delay_s
        self.width = width
        self.started = time.perf_counter()
        self.last = (0, self.started)  # stages done and when, at the last call
        self.shown = False
        self.redraw = stream.isatty() if redraw is None else redraw

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        (before, then), self.last = self.last, (done, now)
        elapsed = now - self.started
        if elapsed < self.delay_s and not self.shown:
            return
        self.shown = True
        filled = round(self.width * done / total)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"{self.label}: stage {done}/{total} [{bar}] " + self._rate(before, done, now - then)
        if self.redraw:
            self.stream.write("\r" + line + ("\n" if done == total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def _rate(self, before: int, done: int, seconds: float) -> str:
        """The rate of the stages since the last call (``before`` of them were done then,
        ``seconds`` ago) and the ETA of the evaluations left at that rate: not from the first
        stage, which includes compiling the kernels where their cache is cold."""
        if done < 2 or seconds <= 0 or done <= before:
            return "ETA after the next stage"
        rate = sum(self.stage_evaluations[before:done]) / seconds
        return f"{rate:.3g} evaluations/s, ETA {sum(self.stage_evaluations[done:]) / rate:.1f} s"

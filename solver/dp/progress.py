"""A one-line progress bar for builds on stderr: stage k/N, evaluation rate, ETA; and the same
figures as JSON in a file for whoever watches the build (``app.jobs``)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import TextIO


class StageProgress:
    """Callable ``(done, total)`` for ``solver.dp.backup.solve``, given each stage's evaluations in
    the order they are solved (``solver.dp.table.stage_evaluations``); silent for builds under a
    moment.

    On a terminal the bar redraws in place (unless ``redraw`` is False: builds at once);
    elsewhere (logs, CI) each update is one line. With ``json_file`` every update also
    replaces that file with ``{"stage", "stages", "evaluations_per_s", "eta_s", "elapsed_s"}``
    (the rate and ETA null until the second stage), written whole: a reader never sees half.
    """

    def __init__(
        self,
        label: str,
        stage_evaluations: list[int],
        stream: TextIO = sys.stderr,
        delay_s: float = 0.5,
        width: int = 24,
        redraw: bool | None = None,
        json_file: Path | None = None,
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
        self.json_file = json_file

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        (before, then), self.last = self.last, (done, now)
        elapsed = now - self.started
        rate = self._rate(before, done, now - then)
        eta = None if rate is None else sum(self.stage_evaluations[done:]) / rate
        if self.json_file is not None:
            figures: dict[str, float | int | None] = {"stage": done, "stages": total}
            figures |= {"evaluations_per_s": rate, "eta_s": eta, "elapsed_s": elapsed}
            self._write_json(figures)
        if elapsed < self.delay_s and not self.shown:
            return
        self.shown = True
        filled = round(self.width * done / total)
        bar = "#" * filled + "." * (self.width - filled)
        figures_text = (
            "ETA after the next stage"
            if rate is None
            else f"{rate:.3g} evaluations/s, ETA {eta:.1f} s"
        )
        line = f"{self.label}: stage {done}/{total} [{bar}] {figures_text}"
        if self.redraw:
            self.stream.write("\r" + line + ("\n" if done == total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def _rate(self, before: int, done: int, seconds: float) -> float | None:
        """The evaluation rate of the stages since the last call (``before`` of them were done
        then, ``seconds`` ago), whence the ETA of the evaluations left: not from the first
        stage, which includes compiling the kernels where their cache is cold (None then)."""
        if done < 2 or seconds <= 0 or done <= before:
            return None
        return sum(self.stage_evaluations[before:done]) / seconds

    def _write_json(self, figures: dict[str, float | int | None]) -> None:
        assert self.json_file is not None
        partial = self.json_file.with_name(self.json_file.name + ".part")
        partial.write_text(json.dumps(figures))
        os.replace(partial, self.json_file)

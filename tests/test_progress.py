"""The build's progress line (``solver.dp.progress``): its ETA comes from the stages done, not from
the first stage's compile."""

from __future__ import annotations

import io

import pytest

from solver.dp import progress


def test_the_eta_is_not_inflated_by_the_first_stage_compile(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = iter([0.0, 60.0, 61.0, 62.5, 63.5])  # built at 0; stage 1 compiles for 60 s
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    stream = io.StringIO()
    bar = progress.StageProgress("t", [10, 100, 100, 100], stream, delay_s=0.0, redraw=False)
    for done in range(1, 5):
        bar(done, 4)
    lines = stream.getvalue().splitlines()
    assert lines[0].endswith("ETA after the next stage")
    assert lines[1].endswith("100 evaluations/s, ETA 2.0 s")  # two stages of 100 left at 100/s
    assert lines[2].endswith("66.7 evaluations/s, ETA 1.5 s")  # the last stage took 1.5 s
    assert lines[3].endswith("ETA 0.0 s")

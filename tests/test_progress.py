"""The build's progress line (``solver.dp.progress``): its ETA comes from the stages done, not from
the first stage's compile."""

from __future__ import annotations

import io
import json
from pathlib import Path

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


def test_the_progress_file_holds_the_figures_of_the_last_stage(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """``json_file``: every stage replaces it with the bar's figures as numbers (the rate and
    ETA null until the second stage), silent builds included; no partial file is left."""
    clock = iter([0.0, 0.1, 0.3, 0.4])
    monkeypatch.setattr(progress.time, "perf_counter", lambda: next(clock))
    file = tmp_path / "progress.json"
    bar = progress.StageProgress("t", [10, 20, 20], io.StringIO(), delay_s=5.0, json_file=file)
    bar(1, 3)
    assert json.loads(file.read_text()) == {
        "stage": 1,
        "stages": 3,
        "evaluations_per_s": None,
        "eta_s": None,
        "elapsed_s": 0.1,
    }
    bar(2, 3)
    second = json.loads(file.read_text())
    assert second["stage"] == 2 and second["evaluations_per_s"] == pytest.approx(100.0)
    assert second["eta_s"] == pytest.approx(0.2) and second["elapsed_s"] == pytest.approx(0.3)
    bar(3, 3)
    assert json.loads(file.read_text())["eta_s"] == 0.0
    assert [p.name for p in tmp_path.iterdir()] == ["progress.json"]

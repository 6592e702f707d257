"""The viewer page in a real headless browser (Debian's chromium driven by Playwright), served
by a real uvicorn process on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, sync_playwright

from solver.build import build_table
from solver.table import Table
from tests.conftest import small_config, uvicorn_serving

CHROMIUM = "/usr/bin/chromium"
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory, small_exact_table: Table) -> Iterator[str]:
    directory = tmp_path_factory.mktemp("viewer")
    assert small_exact_table.path is not None
    (directory / "default.h5").write_bytes(small_exact_table.path.read_bytes())
    paper = small_config(
        "paper", mode="paper", stages=10, horizon_s=10.0, solver='lookup = "nearest"'
    )
    build_table(paper, directory / "paper.h5")
    with uvicorn_serving(directory) as served:
        yield served


def _press_and_drag(page: Page, x: float, y: float, dx_px: float, dy_px: float) -> None:
    """Press at world (x, y) on the 1 m box (the page pads it by 8 %) and drag by pixels."""
    box = page.locator("#plane").bounding_box()
    assert box is not None
    size, origin = 1.16, -0.08
    px = box["x"] + (x - origin) / size * box["width"]
    py = box["y"] + box["height"] - (y - origin) / size * box["height"]
    page.mouse.move(px, py)
    page.mouse.down()
    page.mouse.move(px + dx_px, py + dy_px, steps=5)
    page.mouse.up()


def test_viewer_draws_paths(url: str, tmp_path: Path) -> None:
    errors: list[str] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1100, "height": 780})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url + "/")
        page.wait_for_selector("body[data-ready=true]")
        assert page.locator("#table").input_value() == "default"

        # a start near (0.05, 0.05), dragged straight up: heading psi = 0
        _press_and_drag(page, 0.05, 0.05, 0, -60)
        page.wait_for_function("Number(document.body.dataset.pathPoints) > 0")
        assert page.locator("#path-points").inner_text() == "11"
        assert page.locator("#end-point").inner_text() == "(1.0000, 1.0000)"
        assert page.locator("#status").inner_text().startswith("reached")
        assert page.locator("#start-point").inner_text().endswith("psi 0.000")
        page.screenshot(path=str(tmp_path / "viewer.png"))
        assert (tmp_path / "viewer.png").stat().st_size > 10_000

        # facing away with the pendulum at its bound: unreachable, and said so
        page.fill("#phi", "0.5")
        _press_and_drag(page, 0.02, 0.02, -60, 0)  # dragged left: psi = +pi/2
        page.wait_for_function("document.body.dataset.reached === 'false'")
        assert page.locator("#status").inner_text().startswith("unreachable")

        # the paper table overlays the open-loop and grid paths (Fig. 3)
        page.select_option("#table", "paper")
        page.wait_for_function("document.getElementById('status').textContent.includes('paper')")
        page.fill("#phi", "0")
        _press_and_drag(page, 0.03, 0.03, 0, -60)
        page.wait_for_function("document.body.dataset.paths === '3'")
        page.screenshot(path=str(tmp_path / "paper.png"))
        browser.close()
    assert errors == []

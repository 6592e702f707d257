"""The viewer page in a real headless browser (Debian's chromium driven by Playwright), served
by a real uvicorn process on loopback."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from playwright.sync_api import Page, sync_playwright

from solver.dp.build import build_table
from solver.dp.table import Table
from tests.conftest import coarse_relative_config, room_config, small_config, uvicorn_serving

CHROMIUM = "/usr/bin/chromium"
TOKEN = "a-token-for-the-viewer-tests"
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
    relative = coarse_relative_config("relative", dynamics="zoh")  # as tables/relative.toml
    build_table(relative, directory / "relative.h5")
    room = room_config(  # on the robot's dynamics, as tables/room.toml
        "room", stages=6, horizon_s=9.0, nx=25, ny=17, npsi=16, nphi=5, ntd=9, npd=9, dynamics="zoh"
    )
    build_table(room, directory / "room.h5")
    with uvicorn_serving(directory, admin_token=TOKEN) as served:
        yield served


def _press_and_drag(
    page: Page,
    x: float,
    y: float,
    dx_px: float,
    dy_px: float,
    view: tuple[float, float] = (1.0, 0.0),
) -> None:
    """Press at world (x, y) and drag by pixels. The page shows the square ``view`` (side,
    lowest coordinate: the 1 m box by default) padded by 8 % of its side."""
    box = page.locator("#plane").bounding_box()
    assert box is not None
    size, origin = 1.16 * view[0], view[1] - 0.08 * view[0]
    px = box["x"] + (x - origin) / size * box["width"]
    py = box["y"] + box["height"] - (y - origin) / size * box["height"]
    page.mouse.move(px, py)
    page.mouse.down()
    page.mouse.move(px + dx_px, py + dy_px, steps=5)
    page.mouse.up()


@contextmanager
def _viewer(url: str, errors: list[str]) -> Iterator[Page]:
    """The viewer's page in headless chromium, ready; console errors appended to ``errors``."""
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page(viewport={"width": 1100, "height": 780})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url + "/")
        page.wait_for_selector("body[data-ready=true]")
        yield page
        browser.close()


def test_viewer_draws_paths(url: str, tmp_path: Path) -> None:
    errors: list[str] = []
    with _viewer(url, errors) as page:
        assert page.locator("#table").input_value() == "default"

        # a start near (0.05, 0.05), dragged straight up: heading psi = 0
        _press_and_drag(page, 0.05, 0.05, 0, -60)
        page.wait_for_selector('body[data-path-points]:not([data-path-points="0"])')
        assert page.locator("#path-points").inner_text() == "11"
        assert page.locator("#end-point").inner_text() == "(1.0000, 1.0000)"
        assert page.locator("#status").inner_text().startswith("reached")
        assert page.locator("#start-point").inner_text().endswith("psi 0.000")
        assert page.evaluate("document.body.dataset.refined") == "true"
        assert page.locator("#cost").inner_text().endswith("(polished)")
        table_cost = float(page.locator("#table-cost").inner_text())
        assert table_cost >= float(page.locator("#cost").inner_text().split()[0])
        page.screenshot(path=str(tmp_path / "viewer.png"))
        assert (tmp_path / "viewer.png").stat().st_size > 10_000
        page.check("#show-table-path")  # the table's path drawn too: the picture changes
        page.screenshot(path=str(tmp_path / "with-table-path.png"))
        assert (tmp_path / "with-table-path.png").read_bytes() != (
            tmp_path / "viewer.png"
        ).read_bytes()

        # facing away with the pendulum at its bound: unreachable, and said so
        page.fill("#phi", "0.5")
        _press_and_drag(page, 0.02, 0.02, -60, 0)  # dragged left: psi = +pi/2
        page.wait_for_selector("body[data-reached=false]")
        assert page.locator("#status").inner_text().startswith("unreachable")

        # the paper table overlays the open-loop and grid paths (Fig. 3)
        page.select_option("#table", "paper")
        page.wait_for_selector("#status:has-text('paper')")
        assert "Euler dynamics" in page.locator("#status").inner_text()
        page.fill("#phi", "0")
        _press_and_drag(page, 0.03, 0.03, 0, -60)
        page.wait_for_selector("body[data-paths='3']")
        assert page.evaluate("document.body.dataset.tracePoints") == "11"  # Euler: chords
        page.screenshot(path=str(tmp_path / "paper.png"))

        # a relative table: click sets the goal, then a start 0.44 m from it heading at it
        page.select_option("#table", "relative")
        page.wait_for_selector("#status:has-text('any goal')")
        assert "zoh dynamics" in page.locator("#status").inner_text()
        view = (2 * 1.6 * 0.6, -1.6 * 0.6)  # the square the page shows around the origin
        page.select_option("#role", "goal")
        _press_and_drag(page, 0.3, -0.2, 0, 0, view)
        goal = page.locator("#goal-point").inner_text()
        gx, gy = (float(v) for v in goal.strip("()").split(","))
        assert abs(gx - 0.3) < 0.01 and abs(gy + 0.2) < 0.01
        page.select_option("#role", "start")
        page.evaluate("document.body.dataset.pathPoints = '0'")
        _press_and_drag(page, gx - 0.03, gy + 0.44, 0, 60, view)  # dragged down: psi = pi
        page.wait_for_selector('body[data-path-points]:not([data-path-points="0"])')
        assert page.locator("#end-point").inner_text() == goal
        assert page.locator("#status").inner_text().startswith("reached")
        assert float(page.evaluate("document.body.dataset.traceGap")) < 1e-6  # zoh: arcs
        page.screenshot(path=str(tmp_path / "relative.png"))
        # beyond the range: refused, naming it (the browser logs the 422 it was answered)
        assert errors == []
        _press_and_drag(page, gx + 0.7, gy, 0, 60, view)
        page.wait_for_selector("#status:text-matches('^refused')")
        assert "beyond the table's range of 0.6 m" in page.locator("#status").inner_text()
    refused = (
        "Failed to load resource: the server responded with a status of 422 (Unprocessable Entity)"
    )
    assert errors == [refused] * 2  # the polished path's request and the table path's


def test_the_api_docs_render_with_no_network(url: str) -> None:
    """``/docs`` draws Swagger UI from files the service serves itself: every request the page
    makes goes to the service, and the operations of the schema are listed."""
    requested: list[str] = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        page = browser.new_page()
        page.on("request", lambda r: requested.append(r.url))
        page.goto(url + "/docs")
        page.wait_for_selector(".opblock-summary-path:has-text('/v1/tables/{name}/path')")
        assert "sphere-dp" in page.locator(".info .title").inner_text()
        browser.close()
    assert requested and all(r.startswith(url) for r in requested), requested


def test_viewer_draws_a_room(url: str, tmp_path: Path) -> None:
    """A room's walls, obstacles and clearance zones are drawn with the plane's axes in metres
    and the cost-to-go's colour scale; a path goes round the pillar and the cabinet to the goal,
    each stage drawn as the arc of eq. 2 the robot rolls (the page's own RK4, ending on the
    server's next state); a robot driven from the start by the control endpoint arrives at the
    plan's cost; a start within an obstacle's clearance is refused, naming it."""
    errors: list[str] = []
    with _viewer(url, errors) as page:
        page.select_option("#table", "room")
        page.wait_for_selector("body[data-obstacles='2']")
        assert "zoh dynamics" in page.locator("#status").inner_text()
        view = (1.4, 0.0)  # the room's walls: 1.4 m x 1 m from the origin
        assert page.evaluate("document.body.dataset.axes") == (
            "x 0 0.2 0.4 0.6 0.8 1 1.2 1.4; y 0 0.2 0.4 0.6 0.8 1 1.2 1.4"
        )
        assert page.evaluate("document.body.dataset.costScale").startswith("0 … ")
        _press_and_drag(page, 0.3, 0.8, 60, 0, view)  # dragged right: psi = -pi/2
        page.wait_for_selector('body[data-path-points]:not([data-path-points="0"])')
        assert page.locator("#status").inner_text().startswith("reached")
        assert page.locator("#end-point").inner_text() == "(1.2000, 0.3500)"
        assert page.evaluate("document.body.dataset.refined") == "true"
        assert page.evaluate("document.body.dataset.tracePoints") == str(6 * 16 + 1)
        assert float(page.evaluate("document.body.dataset.traceGap")) < 1e-6
        page.screenshot(path=str(tmp_path / "room.png"))

        page.click("#drive")
        page.wait_for_selector("body[data-driven=done]", timeout=60_000)
        assert page.locator("#status").inner_text().startswith("driven by the control endpoint")
        assert float(page.evaluate("document.body.dataset.driveError")) < 1e-3
        planned = float(page.locator("#cost").inner_text().split()[0])
        assert abs(float(page.evaluate("document.body.dataset.driveCost")) / planned - 1) < 1e-3
        page.screenshot(path=str(tmp_path / "room-driven.png"))
        assert errors == []
        _press_and_drag(page, 0.55, 0.4, 60, 0, view)  # beside the pillar, within its clearance
        page.wait_for_selector("#status:text-matches('^refused')")
        assert "of obstacle 'pillar'" in page.locator("#status").inner_text()
    refused = (
        "Failed to load resource: the server responded with a status of 422 (Unprocessable Entity)"
    )
    assert errors == [refused] * 2


def test_viewer_draws_a_room_and_has_the_service_build_it(url: str, tmp_path: Path) -> None:
    """The room editor: a 1.4 m x 1 m room with a disc and the dock drawn on the plane, sent
    with a wrong token (refused, saying so) and then the right one; the job's progress shown
    until the new table is served and selected, and a path planned in it round the disc."""
    errors: list[str] = []
    view = (1.4, 0.0)
    with _viewer(url, errors) as page:
        page.click("#room-editor summary")
        for field, value in (("#room-width", "1.4"), ("#room-depth", "1.0")):
            page.fill(field, value)
            page.dispatch_event(field, "change")
        page.fill("#room-radius", "0.05")
        _press_and_drag(page, 0.7, 0.3, 0, 0, view)
        page.wait_for_selector("body[data-draft-obstacles='1']")
        page.select_option("#room-tool", "dock")
        _press_and_drag(page, 1.15, 0.5, 0, 0, view)
        page.screenshot(path=str(tmp_path / "editor.png"))
        page.fill("#room-token", "not-the-token")
        page.click("#room-build")
        page.wait_for_selector("#room-job:has-text('refused (401)')")
        page.fill("#room-token", TOKEN)
        page.click("#room-build")
        page.wait_for_selector("body[data-built='my-room']", timeout=120_000)
        assert "built and served" in (page.locator("#room-job").text_content() or "")
        assert page.locator("#table").input_value() == "my-room"
        page.wait_for_selector("body[data-obstacles='1']")
        _press_and_drag(page, 0.3, 0.7, 60, 0, view)  # dragged right: psi = -pi/2
        page.wait_for_selector('body[data-path-points]:not([data-path-points="0"])')
        page.screenshot(path=str(tmp_path / "built-room.png"))
        assert page.locator("#status").inner_text().startswith("reached")
    unauthorized = (
        "Failed to load resource: the server responded with a status of 401 (Unauthorized)"
    )
    assert errors == [unauthorized]

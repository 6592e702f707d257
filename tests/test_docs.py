"""Every ``curl`` example in the README and docs/ works: each is sent, as written, to a real
uvicorn process serving small tables under the examples' names (``default``, ``relative``),
and answers 200 with JSON (a table put to be built: 202)."""

from __future__ import annotations

import json
import re
import shlex
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from solver.dp.build import build_table
from solver.model.parse import SCHEMA
from tests.conftest import ROOT, relative_config, small_config, uvicorn_serving

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
EXAMPLE_HOST = "http://127.0.0.1:8000"


def _examples() -> list[tuple[str, str]]:
    """(file name, command) of every curl command in the docs, continuation lines joined."""
    found = []
    for file in DOCS:
        text = file.read_text().replace("\\\n", " ")
        for line in text.splitlines():
            if line.lstrip().startswith("curl "):
                found.append((file.name, line.strip()))
    return found


TOKEN = "a-token-for-the-docs-examples"


def _request(command: str) -> tuple[str, str, bytes | None, dict[str, str]]:
    """A curl command's method, URL, body (``-d @FILE``: that file of this repository) and
    headers (the options the examples use: -s, -X, -H, -d), ``$SPHERE_DP_ADMIN_TOKEN`` as the
    server's token."""
    words = shlex.split(command.replace("$SPHERE_DP_ADMIN_TOKEN", TOKEN), comments=True)[1:]
    method, url, body, headers = "GET", "", None, {}
    while words:
        word = words.pop(0)
        if word == "-X":
            method = words.pop(0)
        elif word == "-d":
            data = words.pop(0)
            body = (ROOT / data[1:]).read_bytes() if data.startswith("@") else data.encode()
        elif word == "-H":
            key, _, value = words.pop(0).partition(":")
            headers[key.strip().lower()] = value.strip()
        elif word.startswith("-"):
            assert word == "-s", f"an option this test does not know: {word}"
        else:
            url = word
    return method, url, body, headers


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    directory = tmp_path_factory.mktemp("docs")
    build_table(small_config("default", horizon_s=8.0), directory / "default.h5")
    relative = relative_config("relative", range_m=1.5, half=1.6, stages=5, horizon_s=8.0)
    build_table(relative, directory / "relative.h5")
    with uvicorn_serving(directory, admin_token=TOKEN) as url:
        yield url


def test_the_docs_have_examples() -> None:
    assert len(_examples()) >= 9
    assert {name for name, _ in _examples()} >= {"README.md", "http-api.md"}


@pytest.mark.parametrize(("file", "command"), _examples())
def test_each_example_answers(server: str, file: str, command: str) -> None:
    method, url, body, headers = _request(command)
    assert url.startswith(EXAMPLE_HOST), url
    if body is not None:
        assert headers.get("content-type") == "application/json", command
    response = httpx.request(
        method, server + url[len(EXAMPLE_HOST) :], content=body, headers=headers, timeout=30
    )
    expected = 202 if method == "PUT" else 200  # a table built on request: the job, accepted
    assert response.status_code == expected, (file, command, response.text)
    assert json.loads(response.text)
    assert not re.search(r"Traceback|\.py\b", response.text)


def test_every_file_the_docs_name_exists() -> None:
    """A path of this repository's code in the README or docs/ (``solver/...``, ``app/...``,
    ``references/...``, ``benchmarks/...``, ``tests/...``) names a file or folder that exists,
    and a dotted module name (``solver.nlp.polish``) a module that exists (a config key such
    as ``solver.lookup`` aside)."""
    missing = []
    for file in DOCS:
        text = file.read_text()
        for path in re.findall(r"\b((?:solver|app|references|benchmarks|tests)/[\w/.-]*\w)", text):
            if not (ROOT / path).exists():
                missing.append(f"{file.name}: {path}")
        for dotted in re.findall(r"`((?:solver|app|references)(?:\.[a-z_]+)+)", text):
            parts = dotted.split(".")
            if parts[0] == "solver" and parts[1] in SCHEMA["solver"]:
                continue  # a config key ([solver] lookup), not a module
            found = any(
                (ROOT / Path(*parts[:i])).with_suffix(".py").exists()
                or (ROOT / Path(*parts[:i]) / "__init__.py").exists()
                for i in range(len(parts), 1, -1)
            )
            if not found:
                missing.append(f"{file.name}: {dotted}")
    assert not missing, "\n".join(missing)


def test_the_algorithm_lists_the_polish_strategy_as_declared() -> None:
    """docs/algorithm.md explains the stages of ``STRATEGY`` in the order they run."""
    from solver.plan.strategy import STRATEGY

    text = (ROOT / "docs" / "algorithm.md").read_text()
    section = text[text.index("**The polish strategy**") :]
    listed = re.findall(r"^  \d\. `(\w+)`:", section, re.M)
    assert listed == [stage.name for stage in STRATEGY]


def test_every_constant_of_the_strategy_has_its_tuning_figures() -> None:
    """Each of ``solver.plan.strategy.CONSTANTS`` is a constant of the strategy and has a row of
    the tuning set's figures in docs/benchmarks.md's ablation section, as do its stages."""
    import solver.plan.strategy as strategy

    text = (ROOT / "docs" / "benchmarks.md").read_text()
    section = text[text.index("## The polish strategy, stage by stage") :]
    section = section[: section.index("\n## ")]
    for name in strategy.CONSTANTS:
        assert hasattr(strategy, name)
        assert f"| `{name}`" in section, name
    for stage in strategy.STRATEGY[1:]:  # the first, the table's own plan, cannot be dropped
        assert f"| without `{stage.name}`" in section, stage.name

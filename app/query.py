"""The query string of ``GET .../control``, parsed by hand.

This is the hot endpoint: FastAPI's per-parameter validation costs more than the re-optimised
control itself (measured by ``benchmarks/service.py``), so the six parameters are parsed here
with the same rules and error shape as the rest of the API (422 naming the field), and
declared to OpenAPI by ``PARAMETERS``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl

from solver.plan.policy import METHODS

_FLOATS = (("x", "[m]", True), ("y", "[m]", True), ("psi", "[rad]", True), ("phi", "[rad]", True))
_GOAL = ("goal_x", "goal_y")
NAMES = frozenset({*(name for name, _, _ in _FLOATS), *_GOAL, "stage", "method"})
# Numbers as plain ASCII decimals (what JSON allows, a leading '+' too); integers as digits.
# Python's float() and int() would also take '1_0', ' 1 ', 'infinity' and non-ASCII digits.
_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_INTEGER = re.compile(r"-?[0-9]+")
_NOT_FINITE = frozenset({"inf", "+inf", "-inf", "infinity", "+infinity", "-infinity", "nan"})


@dataclass(frozen=True)
class ControlQuery:
    state: tuple[float, float, float, float]
    stage: int
    method: str
    goal: tuple[float, float] | None  # relative tables only: goal_x, goal_y in world coordinates


class QueryError(ValueError):
    def __init__(self, field: str, message: str, kind: str) -> None:
        super().__init__(message)
        self.field = field
        self.kind = kind


def parse_control_query(query_string: bytes) -> ControlQuery:
    """The state, stage, method and goal of a control request; ``QueryError`` names the field,
    an unknown parameter too (``Phi=0.4`` is not ``phi``)."""
    query = _pairs(query_string)
    for name in query:
        if name not in NAMES:
            raise QueryError(
                name, f"Unknown query parameter; expected one of {', '.join(sorted(NAMES))}",
                "extra_forbidden",
            )  # fmt: skip
    values = [_number(query, name, required) for name, _, required in _FLOATS]
    goal_x, goal_y = (_number(query, name, False, None) for name in _GOAL)
    if (goal_x is None) != (goal_y is None):
        missing = "goal_y" if goal_y is None else "goal_x"
        raise QueryError(missing, "Field required with the other goal coordinate", "missing")
    stage_text = query.get("stage", "0")
    if not _INTEGER.fullmatch(stage_text):
        raise QueryError(
            "stage", f"Input should be a valid integer, got {stage_text!r}", "int_parsing"
        )
    stage = int(stage_text)
    method = query.get("method", "reoptimised")
    if method not in METHODS:
        raise QueryError(
            "method",
            "Input should be " + ", ".join(f"'{m}'" for m in METHODS[:-1]) + f" or '{METHODS[-1]}'",
            "literal_error",
        )
    goal = None if goal_x is None or goal_y is None else (goal_x, goal_y)
    return ControlQuery((values[0], values[1], values[2], values[3]), stage, method, goal)  # type: ignore[arg-type]


def _pairs(query_string: bytes) -> dict[str, str]:
    """The query string's name-value pairs, the last of a repeated name kept (as Starlette's
    ``request.query_params``); percent-decoded only when it has escapes."""
    text = query_string.decode("latin-1")
    if "%" in text or "+" in text:
        return dict(parse_qsl(text, keep_blank_values=True))
    return dict(pair.partition("=")[::2] for pair in text.split("&") if pair)


def _number(
    query: Mapping[str, str], name: str, required: bool, default: float | None = 0.0
) -> float | None:
    text = query.get(name)
    if text is None:
        if required:
            raise QueryError(name, "Field required", "missing")
        return default
    if text.lower() in _NOT_FINITE:
        raise QueryError(name, f"Input should be a finite number, got {text!r}", "finite_number")
    if not _DECIMAL.fullmatch(text):
        raise QueryError(name, f"Input should be a valid number, got {text!r}", "float_parsing")
    value = float(text)
    if not math.isfinite(value):  # past the float range, 1e999
        raise QueryError(name, f"Input should be a finite number, got {text!r}", "finite_number")
    return value


PARAMETERS: list[dict[str, Any]] = [
    {"name": "name", "in": "path", "required": True, "schema": {"type": "string"}},
    *(
        {
            "name": name,
            "in": "query",
            "required": required,
            "description": f"{name} {unit}, a finite number",
            "schema": {"type": "number", **({} if required else {"default": 0.0})},
        }
        for name, unit, required in _FLOATS
    ),
    {
        "name": "stage",
        "in": "query",
        "required": False,
        "description": "stages already spent, 0 <= stage <= N-1",
        "schema": {"type": "integer", "default": 0},
    },
    {
        "name": "method",
        "in": "query",
        "required": False,
        "schema": {"type": "string", "enum": list(METHODS), "default": "reoptimised"},
    },
    *(
        {
            "name": name,
            "in": "query",
            "required": False,
            "description": f"goal {name[-1]} [m] in world coordinates, both or neither: "
            "required by a relative table; a workspace table's goal is fixed",
            "schema": {"type": "number"},
        }
        for name in _GOAL
    ),
]

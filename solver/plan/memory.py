"""The plans a process served, so that asking at every stage follows them (docs/http-api.md).

A robot on a plan asks for the control at each stage from the state the plan's last control
led to. The plan from there is the tail of the one it is on (Bellman's principle: the tail of
an optimal plan is optimal), so the control endpoint answers from the plans it has served
(``solver.plan.controller``): the same plan's control where the state is on it, a polish of its
tail where the state is near it. Each table's memory (``plans_of``) holds the last
``MEMORY_PLANS`` plans, in the table's frame; a reloaded table starts with none.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from solver.dp.table import Table

MEMORY_PLANS = 256


@dataclass(frozen=True)
class Plan:
    """A polished plan from stage ``first``: its states (n + 1, 4) and controls (n, 2) in the
    table's frame, the world goal it was planned toward (None on a workspace table) and the
    rotation of its frame (``solver.plan.relative``)."""

    first: int
    states: np.ndarray
    controls: np.ndarray
    goal: tuple[float, float] | None
    rotation: float

    def cost_from(self, stage: int, phi_dot_weight: float, dt_s: float) -> float:
        """J of the plan's controls from ``stage`` on (eq. 19)."""
        u = self.controls[stage - self.first :]
        return float(dt_s * np.sum(u[:, 0] ** 2 + phi_dot_weight * u[:, 1] ** 2))


def distance(
    plan: Plan, stage: int, state: tuple[float, float, float, float]
) -> tuple[float, float]:
    """How far ``state`` (the table's frame) is from ``plan``'s state at ``stage``: the
    position's distance (m) and the larger of the angles' (rad, the heading's wrapped)."""
    s = plan.states[stage - plan.first]
    position = math.hypot(state[0] - s[0], state[1] - s[1])
    heading = abs(math.remainder(state[2] - s[2], 2 * math.pi))
    return position, max(heading, abs(state[3] - s[3]))


class PlanMemory:
    """The last ``size`` plans served, least recently used dropped first; thread-safe."""

    def __init__(self, size: int = MEMORY_PLANS) -> None:
        self._plans: OrderedDict[int, Plan] = OrderedDict()
        self._size = size
        self._lock = threading.Lock()
        self._count = 0

    def add(self, plan: Plan) -> None:
        with self._lock:
            self._count += 1
            self._plans[self._count] = plan
            while len(self._plans) > self._size:
                self._plans.popitem(last=False)

    def candidates(self, stage: int, goal: tuple[float, float] | None) -> list[tuple[int, Plan]]:
        """The plans toward ``goal`` that cover ``stage``, most recent first."""
        with self._lock:
            found = [
                (key, plan) for key, plan in self._plans.items()
                if plan.goal == goal and plan.first <= stage < plan.first + len(plan.controls)
            ]  # fmt: skip
        return found[::-1]

    def touch(self, key: int) -> None:
        """Mark a plan used (kept longer)."""
        with self._lock:
            if key in self._plans:
                self._plans.move_to_end(key)


_MEMORIES: dict[int, PlanMemory] = {}  # by the table's id, dropped with the table
_MEMORIES_LOCK = threading.Lock()


def plans_of(table: Table) -> PlanMemory:
    """The plans served from ``table`` in this process: its own memory, created on first use
    and dropped with the table."""
    with _MEMORIES_LOCK:
        key = id(table)
        if key not in _MEMORIES:
            _MEMORIES[key] = PlanMemory()
            weakref.finalize(table, _MEMORIES.pop, key, None)
        return _MEMORIES[key]

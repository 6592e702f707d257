"""Request and response bodies of the HTTP contract (docs/http-api.md). Units are SI: m, rad,
s, rad/s.

Numbers must be finite: JSON's ``NaN`` and ``Infinity`` literals are refused with a 422.
A cost-to-go of ``null`` means the goal cannot be reached in time from that state.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Finite = Annotated[float, Field(allow_inf_nan=False)]
# solver.plan.policy.METHODS and solver.plan.rollout.MODES, spelled out for the type checker (a test
# checks that they agree)
Method = Literal["nearest", "interpolated", "reoptimised", "refined"]
PathMode = Literal["closed_loop", "open_loop", "grid"]


# The most states a batch may list: longer lists are refused by length before any is parsed.
MAX_STATES = 10_000


class _Strict(BaseModel):
    """Unknown fields refused; numbers as JSON numbers, booleans as JSON booleans (no "0.5",
    no true for 1)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class State(_Strict):
    x: Finite = Field(description="contact point x [m]")
    y: Finite = Field(description="contact point y [m]")
    psi: Finite = Field(description="holonomy (heading) angle [rad]")
    phi: Finite = Field(description="pendulum side angle [rad]")


class Goal(_Strict):
    x: Finite
    y: Finite


class Violation(BaseModel):
    """How a state lies outside the admissible region."""

    field: str = Field(description="the state component: x, y, psi or phi")
    bound: str = Field(description="the bound crossed, or the obstacle whose clearance it is in")
    excess: float = Field(description="by how much [m or rad]")


class Control(BaseModel):
    """The optimal control for one state at one stage."""

    table: str
    stage: int
    state: State
    theta_dot: float = Field(description="shell rate [rad/s]")
    phi_dot: float = Field(description="pendulum rate [rad/s]")
    omega_shaft: float = Field(description="shaft motor speed [rad/s] (eq. 13)")
    omega_pendulum: float = Field(description="pendulum motor speed [rad/s] (eq. 13)")
    cost_to_go: float | None = Field(description="J from this state; null if unreachable")
    feasible: bool = Field(description="the goal can be reached in the remaining time")
    method: Method
    violations: list[Violation] = Field(
        description="where the state lies outside the admissible region (within the recovery "
        "margin): the control then brings it back, and feasible is false; empty inside"
    )


class ControlsRequest(_Strict):
    states: list[Annotated[list[Finite], Field(min_length=4, max_length=4)]] = Field(
        description="states as [x, y, psi, phi] rows", min_length=1, max_length=MAX_STATES
    )
    stage: int = 0
    method: Method = "reoptimised"
    goal: Goal | None = Field(None, description="world coordinates; only for relative tables")


class Controls(BaseModel):
    """Columnar controls, one entry per requested state."""

    table: str
    stage: int
    method: Method
    theta_dot: list[float]
    phi_dot: list[float]
    omega_shaft: list[float]
    omega_pendulum: list[float]
    cost_to_go: list[float | None]
    feasible: list[bool]


class PathRequest(_Strict):
    start: State
    mode: PathMode = "closed_loop"
    goal: Goal | None = Field(
        None, description="world coordinates; required by relative tables, else the fixed goal"
    )
    refine: bool = Field(
        True,
        description="closed loop: polish the table's path into the local optimum of the "
        "discrete problem (false: the table's path as it is)",
    )


class Optimality(BaseModel):
    """How a polish ended (the SQP on the discrete problem from the table's path, and where its
    QP failed the restoration or the elastic SQP: solver/nlp/sqp.py)."""

    converged: bool
    iterations: int
    kkt_residual: float = Field(description="stationarity residual, relative to the gradient")
    max_violation: float = Field(description="largest constraint violation [m or rad]")


class Path(BaseModel):
    """A rolled-out path: N+1 states, N controls (docs/http-api.md)."""

    table: str
    mode: PathMode
    start: State
    goal: Goal
    t: list[float]
    x: list[float]
    y: list[float]
    psi: list[float]
    phi: list[float]
    theta_dot: list[float]
    phi_dot: list[float]
    omega_shaft: list[float]
    omega_pendulum: list[float]
    cost: float = Field(description="J = sum dt*(theta_dot^2 + w*phi_dot^2) (eq. 19)")
    energy: float = Field(description="sum dt*(omega_shaft^2 + omega_pendulum^2)")
    terminal_error: float = Field(description="distance from the last position to the goal [m]")
    reached: bool = Field(description="terminal_error is within the table's goal tolerance")
    feasible: bool = Field(
        description="the goal can be reached from the start in time: for a polished request "
        "(the default closed loop), whether this path reaches it with every state and control "
        "in bounds; with refine false, the table's verdict at the start"
    )
    admissible: bool = Field(description="every state and control is inside its bounds")
    deviates_at: int | None = Field(
        None,
        description="closed loop: the first stage where the path leaves the feedback rule of "
        "the control endpoint's `reoptimised` method on a workspace table (there the rule alone "
        "would not reach the goal admissibly, or a rollout of it found a cheaper path); null "
        "when it follows the rule throughout; of the table's path where it was polished",
    )
    refined: bool = Field(
        False, description="the path is the table's path polished into the local optimum"
    )
    table_cost: float | None = Field(
        None, description="the table's path's cost J, where a polish was tried"
    )
    optimality: Optimality | None = Field(None, description="the polish, where one was tried")
    refine_note: str | None = Field(
        None, description="why a polish that was tried is not the answer (refined false)"
    )


class TableList(BaseModel):
    tables: list[dict[str, Any]]


class Problem(BaseModel):
    """Error body: what is wrong, naming the field."""

    detail: Any


JobState = Literal["queued", "running", "done", "failed", "cancelled"]


class BuildEstimate(BaseModel):
    """What a build asks for: states, controls, stages, states x controls x stages, bytes."""

    states: int
    controls: int
    stages: int
    evaluations: int
    bytes: int


class BuildProgress(BaseModel):
    """A running build's progress: stages done of all, the rate and ETA from the stages done
    (null until the second), seconds since it began."""

    stage: int
    stages: int
    evaluations_per_s: float | None
    eta_s: float | None
    elapsed_s: float


class Job(BaseModel):
    """A table built on request (``app.jobs``): ``queued``, ``running``, then ``done``,
    ``failed`` (``reason`` says why) or ``cancelled``; times in UTC, ISO 8601."""

    id: str
    table: str
    state: JobState
    created_at: str
    started_at: str | None
    finished_at: str | None
    reason: str | None
    cancel_requested: bool
    estimate: BuildEstimate
    progress: BuildProgress | None


class JobList(BaseModel):
    jobs: list[Job]

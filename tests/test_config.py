"""Config loading and validation: every error names the key."""

from __future__ import annotations

import pytest

from solver.model.errors import ConfigError
from solver.model.parse import load_config, parse_config
from tests.conftest import ROOT, config_text


def test_shipped_configs_load() -> None:
    paper = load_config(ROOT / "tables" / "paper.toml")
    assert paper.name == "paper" and paper.mode == "paper" and paper.lookup == "nearest"
    assert paper.state_shape == (11, 11, 11, 6)
    assert paper.control_shape == (16, 15)
    # the paper's quantization: psi -1.57, -1.27, ..., 1.43; phi -0.52, ..., 0.48
    assert paper.state_grid[2].values()[1] == pytest.approx(-1.27)
    assert paper.state_grid[3].values()[-1] == pytest.approx(0.48)
    assert paper.control_grid[1].values()[0] == pytest.approx(-0.7)
    assert paper.dt_s == 1.0 and paper.phi_dot_weight == 4.0
    default = load_config(ROOT / "tables" / "default.toml")
    assert default.mode == "exact" and default.goal == (1.0, 1.0) and default.stages == 10
    assert paper.dynamics == default.dynamics == "euler"  # the paper's problem and benchmark
    assert load_config(ROOT / "tables" / "relative.toml").dynamics == "zoh"  # a robot's


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: "colour = 1\n" + t, "unknown key 'colour'"),
        (
            lambda t: t.replace('dynamics = "euler"', 'dynamics = "rk4"'),
            "dynamics: must be one of euler, zoh, got 'rk4'",
        ),
        (lambda t: t.replace("radius_m = 0.2", "radius_m = 0.2\nwheels = 3"), "robot.wheels"),
        (
            lambda t: t.replace("x_m = [0.0, 1.0]", "x_m = [1.0, 0.0]"),
            "bounds.x_m: lo=1 must be < hi=0",
        ),
        (
            lambda t: t.replace("x = [0.0, 1.0, 6]", "x = [0.0, 1.0, 0]"),
            "grid.x: the grid needs at least 2",
        ),
        (
            lambda t: t.replace(
                "theta_dot = [0.0, 1.5707963267948966, 5]",
                "theta_dot = [0.0, 1.5707963267948966, 0]",
            ),
            "grid.theta_dot",
        ),
        (lambda t: t.replace("stages = 4", "stages = 0"), "task.stages: must be >= 1"),
        (
            lambda t: t.replace("goal = [1.0, 1.0]", "goal = [1.5, 1.0]"),
            "task.goal: x=1.5 is outside",
        ),
        (
            lambda t: t.replace("goal = [1.0, 1.0]", "goal = [1.0]"),
            "task.goal: must be a list of two",
        ),
        (lambda t: t.replace("horizon_s = 4.0", "horizon_s = -1.0"), "task.horizon_s: must be > 0"),
        (
            lambda t: t.replace("horizon_s = 4.0", 'horizon_s = "ten"'),
            "task.horizon_s: must be a number",
        ),
        (lambda t: t.replace("stages = 4", "stages = 2.5"), "task.stages: must be an integer"),
        (
            lambda t: t.replace("x = [0.0, 1.0, 6]", "x = [0.0, 1.2, 6]"),
            "grid.x: grid [0, 1.2] leaves",
        ),
        (
            lambda t: t.replace('mode = "exact"', 'mode = "fast"'),
            "mode: must be one of paper, exact",
        ),
        (
            lambda t: (
                t.replace("[robot]\n", "")
                .replace("radius_m = 0.2\n", "")
                .replace("gear_shaft = 8.0\n", "")
                .replace("gear_pendulum = 16.0\n", "")
            ),
            "missing table [robot]",
        ),
        (lambda t: t + 'lookup = "nearest"\n', "solver.lookup: exact mode interpolates"),
        (lambda t: t + "terminal_penalty = 10.0\n", "solver.terminal_penalty: only paper mode"),
        (lambda t: t.replace("stages = 4", "stages = 1"), "exact mode needs at least 2 stages"),
        (lambda t: t + "rollout_refine = 0\n", "solver.rollout_refine: must be >= 1"),
        (lambda t: t + "rollout_candidates = -1\n", "solver.rollout_candidates: must be >= 0"),
        (
            lambda t: t.replace("x = [0.0, 1.0, 6]", "x = [0.5, 0.5, 6]"),
            "grid.x: lo=0.5 must be < hi=0.5",
        ),
        (lambda t: t + "[[", "invalid TOML"),
        (
            lambda t: t.replace(
                "theta_dot = [0.0, 1.5707963267948966, 5]",
                "theta_dot = [0.0, 1.5707963267948966, 20000]",
            ),
            "controls; a table holds at most 65,535",
        ),
    ],
)
def test_config_errors_name_the_key(edit, message) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError) as err:
        parse_config(edit(config_text()), name="bad")
    assert message in str(err.value)


def test_load_config_names_the_file(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "broken.toml"
    path.write_text(config_text().replace("stages = 4", "stages = 0"))
    with pytest.raises(ConfigError, match=r"broken\.toml: task\.stages"):
        load_config(path)
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.toml")


def test_check_state_names_field_and_bound() -> None:
    cfg = parse_config(config_text(), name="c")
    cfg.check_state((0.5, 0.5, 0.0, 0.0))
    with pytest.raises(
        ValueError, match=r"psi=2 is outside the admissible range \[-1.5708, 1.5708\]"
    ):
        cfg.check_state((0.5, 0.5, 2.0, 0.0))
    with pytest.raises(ValueError, match="y must be a finite number"):
        cfg.check_state((0.5, float("nan"), 0.0, 0.0))

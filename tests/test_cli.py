"""``python -m solver``: its commands and exit codes (0 ok, 1 failure, 2 usage or config)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from solver.warmup import PARTS
from tests.conftest import ROOT, config_text


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "solver", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"},
        timeout=600,  # a cold numba cache compiles the polish first
    )


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A directory with tables/a.toml and tables/b.toml, built by ``build`` with no argument."""
    work = tmp_path_factory.mktemp("cli")
    (work / "tables").mkdir()
    (work / "tables" / "a.toml").write_text(config_text(horizon_s=8.0))
    (work / "tables" / "b.toml").write_text(
        config_text(mode="paper", solver='lookup = "nearest"\nterminal_penalty = 100.0')
    )
    result = run("build", cwd=work)
    assert result.returncode == 0, result.stderr
    assert "a: 840 states x 20 controls x 4 stages" in result.stdout
    assert "evaluations/s" in result.stdout and "MB -> tables/b.h5" in result.stdout
    for name in "ab":  # the service's code compiled beside the backups (solver/warmup.py)
        for part in PARTS:
            assert f"{name}: the service's compiled code ({part}) ready in" in result.stdout
    return work


def test_build_writes_every_config(workdir: Path) -> None:
    assert sorted(p.name for p in (workdir / "tables").glob("*.h5")) == ["a.h5", "b.h5"]


def test_build_to_out_dir(workdir: Path, tmp_path: Path) -> None:
    result = run("build", str(workdir / "tables" / "a.toml"), "--out", str(tmp_path), cwd=workdir)
    assert result.returncode == 0 and (tmp_path / "a.h5").is_file()


def test_if_missing_rebuilds_what_other_code_or_another_config_built(tmp_path: Path) -> None:
    """``build --if-missing`` keeps a table built from the same config text by the same code
    (``build_digest``) and rebuilds one built by other code or from another config (another
    grid)."""
    (tmp_path / "tables").mkdir()
    config = tmp_path / "tables" / "a.toml"
    config.write_text(config_text(horizon_s=8.0))
    assert run("build", cwd=tmp_path).returncode == 0
    kept = run("build", "--if-missing", cwd=tmp_path)
    assert kept.returncode == 0 and "is current, not rebuilt" in kept.stdout
    assert "compiled code" not in kept.stdout  # nothing built: nothing compiled beside
    with h5py.File(tmp_path / "tables" / "a.h5", "r+") as f:
        assert len(f.attrs["build_digest"]) == 16
        f.attrs["build_digest"] = "0123456789abcdef"  # as an older solver would have left it
    older = run("build", "--if-missing", cwd=tmp_path)
    assert older.returncode == 0 and "a: 840 states" in older.stdout
    config.write_text(config_text(horizon_s=8.0, nx=7))
    regridded = run("build", "--if-missing", cwd=tmp_path)
    assert regridded.returncode == 0 and "a: 980 states" in regridded.stdout
    assert "is current" in run("build", "--if-missing", cwd=tmp_path).stdout


def test_info_json_has_the_contract_fields(workdir: Path) -> None:
    result = run("info", "tables/a.h5", "--json", cwd=workdir)
    assert result.returncode == 0
    meta = json.loads(result.stdout)
    assert meta["name"] == "a" and meta["kind"] == "workspace" and meta["mode"] == "exact"
    assert meta["state_shape"] == [6, 7, 5, 4] and meta["control_shape"] == [5, 4]
    assert meta["N"] == 4 and meta["build_seconds"] > 0
    assert meta["size_bytes"] == (workdir / "tables" / "a.h5").stat().st_size
    text = run("info", "tables/b.h5", cwd=workdir)
    assert text.returncode == 0 and "paper" in text.stdout


def test_path_json_is_a_path(workdir: Path) -> None:
    result = run("path", "tables/a.h5", "--start", "0.3", "0.2", "0", "0", "--json", cwd=workdir)
    assert result.returncode == 0, result.stderr
    path = json.loads(result.stdout)
    assert path["table"] == "a" and path["mode"] == "closed_loop"
    assert len(path["x"]) == 5 and len(path["theta_dot"]) == 4
    fields = "t y psi phi phi_dot omega_shaft omega_pendulum cost energy terminal_error reached"
    assert set(path) >= {*fields.split(), "feasible", "goal", "start"}
    grid = run("path", "tables/b.h5", "--start", "0", "0", "0", "0", "--mode", "grid", cwd=workdir)
    assert grid.returncode == 0 and grid.stdout.startswith("grid from")


def test_verify(workdir: Path, tmp_path: Path) -> None:
    assert run("verify", "tables/a.h5", cwd=workdir).returncode == 0
    broken = tmp_path / "a.h5"
    broken.write_bytes((workdir / "tables" / "a.h5").read_bytes())
    with h5py.File(broken, "r+") as f:
        offset = f["feasibility"].id.get_offset()
    with open(broken, "r+b") as fh:
        fh.seek(offset)
        fh.write(b"\x00\x01\x02\x03")
    result = run("verify", str(broken), cwd=workdir)
    assert result.returncode == 1 and "sha256" in result.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("path", "tables/a.h5", "--start", "2", "0", "0", "0"), "x=2 is outside"),
        (("path", "tables/a.h5", "--start", "0", "0", "0", "0", "--goal", "0.5", "0.5"), "--goal"),
        (("path", "tables/a.h5", "--start", "0", "0"), "expected 4 arguments"),
        (("path", "tables/a.h5", "--start", "0", "0", "0", "0", "--mode", "x"), "invalid choice"),
        (("frobnicate",), "invalid choice"),
        (("build", "tables/missing.toml"), "cannot read config"),
    ],
)
def test_bad_usage_exits_2(workdir: Path, args: tuple[str, ...], message: str) -> None:
    result = run(*args, cwd=workdir)
    assert result.returncode == 2 and message in result.stderr
    assert "Traceback" not in result.stderr


def test_bad_config_exits_2_and_builds_nothing(tmp_path: Path) -> None:
    (tmp_path / "good.toml").write_text(config_text())
    (tmp_path / "bad.toml").write_text(config_text().replace("x_m = [0.0, 1.0]", "x_m = [1, 0]"))
    result = run("build", "good.toml", "bad.toml", cwd=tmp_path)
    assert result.returncode == 2 and "bad.toml: bounds.x_m" in result.stderr
    assert not list(tmp_path.glob("*.h5"))


def test_unsound_file_exits_1(tmp_path: Path) -> None:
    (tmp_path / "x.h5").write_bytes(b"garbage")
    for command in ("info", "verify", "path"):
        extra = ("--start", "0", "0", "0", "0") if command == "path" else ()
        result = run(command, "x.h5", *extra, cwd=tmp_path)
        assert result.returncode == 1 and "x.h5: not a readable HDF5 file" in result.stderr

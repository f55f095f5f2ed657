"""CLI: archtools space and archtools flops (JSON fields, errors, torch-free analytic path)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from archtools.cli.main import app
from archtools.flops import arch_cost
from archtools.space import Arch, SearchSpace
from archtools.spec import ArchSpec, save_spec

runner = CliRunner()


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    arch = SearchSpace.full().sample(1, rng=4)[0]
    spec = ArchSpec.from_arch(arch, name="t", height=96, width=128, keypoints=9)
    path = tmp_path / "spec.json"
    save_spec(spec, path)
    return path


def run_cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "archtools", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
    )


def test_space_json_has_exact_size() -> None:
    res = runner.invoke(app, ["space", "--format", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert data["size"] == str(SearchSpace.full().size())
    assert data["log10_size"] == pytest.approx(SearchSpace.full().log10_size())
    assert len(data["layers"]) == 16


@pytest.mark.parametrize("fmt", ["table", "md"])
def test_space_human_formats(fmt: str) -> None:
    res = runner.invoke(app, ["space", "--preset", "speedplus", "--format", fmt])
    assert res.exit_code == 0
    assert str(SearchSpace.full().size()) in res.output
    assert "512x768" in res.output


def test_flops_json_fields(spec_file: Path) -> None:
    res = runner.invoke(app, ["flops", str(spec_file), "--format", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    spec_arch = SearchSpace.full().sample(1, rng=4)[0]
    cost = arch_cost(spec_arch, 96, 128)
    assert data["total_flops"] == cost.total_flops
    assert data["total_params"] == cost.total_params
    assert data["convention"] == "fvcore"
    assert data["input"] == {"height": 96, "width": 128}
    assert set(data["stem"]) >= {"flops"} and set(data["head"]) >= {"flops"}
    assert data["fusion"]["name"] == spec_arch.fusion_name
    assert len(data["layers"]) == 16
    assert data["layers"][3]["candidates"] == cost.by_layer()[3]


def test_flops_resolution_and_fma2(spec_file: Path) -> None:
    args = ["flops", str(spec_file), "-r", "200x328", "--convention", "fma2", "-f", "json"]
    res = runner.invoke(app, args)
    data = json.loads(res.output)
    arch = SearchSpace.full().sample(1, rng=4)[0]
    assert data["convention"] == "fma2"
    assert data["total_flops"] == arch_cost(arch, 200, 328, convention="fma2").total_flops


def test_flops_verify_passes(tmp_path: Path) -> None:
    # a two-candidate-per-layer spec: fvcore's trace costs per module called, and what this
    # checks is the command's path (every candidate against fvcore: tests/test_verify.py)
    arch = Arch(tuple(0b11 << (i % 17) for i in range(16)), 2)
    path = tmp_path / "spec.json"
    save_spec(ArchSpec.from_arch(arch, name="t", height=96, width=128, keypoints=9), path)
    res = runner.invoke(app, ["flops", str(path), "--verify", "--format", "json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["verify"]["ok"] is True


def test_flops_analytic_path_does_not_import_torch(spec_file: Path) -> None:
    code = (
        "import sys; from archtools.cli.main import main\n"
        "try:\n    main(['flops', sys.argv[1], '--format', 'json'])\n"
        "except SystemExit:\n    pass\n"
        "sys.stderr.write(str('torch' in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(spec_file)], capture_output=True, text=True
    )
    assert out.stderr.strip().endswith("False")
    assert json.loads(out.stdout)["total_flops"] > 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["flops", "missing.json"], "missing.json"),
        (["space", "--resolution", "12x12"], "height 12 out of range"),
        (["space", "--preset", "linemood"], "did you mean 'linemod'"),
    ],
)
def test_bad_input_one_line_exit_2(args: list[str], needle: str) -> None:
    res = run_cli(*args)
    assert res.returncode == 2
    assert needle in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.stderr


def test_bad_convention_exit_2(spec_file: Path) -> None:
    res = run_cli("flops", str(spec_file), "--convention", "fvcor")
    assert res.returncode == 2 and "unknown convention" in res.stderr


def test_debug_shows_traceback() -> None:
    res = run_cli("flops", "missing.json", env={"ARCHTOOLS_DEBUG": "1"})
    assert res.returncode != 0 and "Traceback" in res.stderr


def test_every_command_module_registers_one_way() -> None:
    """Each cli/commands_*.py defines its commands on a module-level typer ``app`` (no
    ``register`` function), and every module's commands reach the main app."""
    import importlib

    import typer

    import archtools.cli as cli_pkg

    names = sorted(p.stem for p in Path(cli_pkg.__file__).parent.glob("commands_*.py"))

    def names_in(group: Any) -> set[str]:
        subs = getattr(group, "commands", {}).values()
        return {c.name for c in subs} | {n for c in subs for n in names_in(c)}

    every = names_in(typer.main.get_command(app))
    for name in names:
        mod = importlib.import_module(f"archtools.cli.{name}")
        assert isinstance(mod.app, typer.Typer), name
        assert not hasattr(mod, "register"), f"{name}: register() is a second way"
        own = {c.name for c in mod.app.registered_commands} | {
            g.name for g in mod.app.registered_groups if g.name
        }
        assert own <= every, f"{name}: {own - every} not in the main app"

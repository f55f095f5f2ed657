"""The dialect rules on single ops (derived by hand), the comparison and the CLI, torch-free.

Equality with the real tools is shown by ``tests/test_dialects.py``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from archtools.cli.main import app
from archtools.errors import ArchtoolsError
from archtools.flops import arch_cost, get_convention
from archtools.flops.compare import compare_dialects, conventions_table
from archtools.flops.conventions import ALIASES, CONVENTIONS, convention_names
from archtools.flops.ops import activation, batchnorm2d, conv2d, upsample_bilinear
from archtools.space import SearchSpace
from archtools.spec import ArchSpec, load_spec, save_spec

runner = CliRunner()
HW = (6, 10)
N = HW[0] * HW[1]


def f(name: str, op, training: bool = False) -> int:  # type: ignore[no-untyped-def]
    return get_convention(name).flops(op, training)


def test_conv_rules_bias_and_groups() -> None:
    dense = conv2d("c", 8, 4, 3, HW, bias=True)
    dw = conv2d("d", 8, 8, 3, HW, groups=8)
    m, b = 4 * 8 * 9 * N, 4 * N
    assert (f("fvcore", dense), f("macs", dense), f("thop", dense)) == (m, m, m)
    assert f("torch", dense) == f("fma2", dense) == 2 * m
    for name in ("ptflops-pytorch", "ptflops-pytorch-nofunc", "ptflops-aten", "torchinfo"):
        assert f(name, dense) == m + b
    assert f("deepspeed", dense) == f("calflops", dense) == 2 * m + b
    mdw = 8 * 9 * N
    # forward 2M + grad_input 2M + grad_weight: 2M*groups (the tool) or 2M (corrected)
    assert f("torch-train", dw) == 2 * mdw + 2 * mdw + 2 * mdw * 8
    assert f("torch-train-corrected", dw) == 6 * mdw
    first = conv2d("s", 3, 8, 3, HW, input_grad=False)
    assert f("torch-train", first) == 4 * first.macs  # no grad_input for the image


def test_batchnorm_rules_and_modes() -> None:
    bn, plain = batchnorm2d("b", 8, HW), batchnorm2d("p", 8, HW, affine=False)
    e = 8 * N
    assert (f("fvcore", bn), f("fvcore", plain)) == (2 * e, e)
    assert (f("fvcore", bn, True), f("fvcore", plain, True)) == (5 * e, 4 * e)
    assert (f("deepspeed", bn, True), f("deepspeed", plain, True)) == (5 * e, 4 * e)
    assert (f("thop", bn), f("thop", plain), f("thop", bn, True)) == (4 * e, 2 * e, 4 * e)
    assert f("calflops", bn, True) == f("ptflops-pytorch", bn, True) == 2 * e  # always eval
    assert (f("torchinfo", bn), f("torchinfo", plain)) == (16, 0)
    assert f("torch", bn) == f("ptflops-aten", bn) == f("macs", bn) == 0


def test_activation_and_upsample_rules() -> None:
    silu, sig = activation("a", 8, HW), activation("g", 8, HW, act="sigmoid")
    for name in ("ptflops-pytorch", "deepspeed", "calflops"):
        assert (f(name, silu), f(name, sig)) == (8 * N, 0)
    assert f("fvcore", silu) == f("thop", silu) == f("ptflops-pytorch-nofunc", silu) == 0
    sized = upsample_bilinear("u", 4, (12, 20), in_hw=HW)
    scaled = upsample_bilinear("u", 4, (12, 20), in_hw=HW, sized=False)
    out = 4 * 12 * 20
    assert f("fvcore", sized) == 4 * out and f("ptflops-pytorch", sized) == out
    assert f("deepspeed", sized) == f("calflops", sized) == 12 * 20  # size= drops N and C
    assert f("deepspeed", scaled) == out and f("calflops", scaled) == 4 * N


def test_registry_aliases_and_errors() -> None:
    assert next(iter(CONVENTIONS)) == "fvcore" and ALIASES == {"fma2": "torch"}
    assert convention_names()[-1] == "fma2"
    fma2 = get_convention("fma2")
    assert fma2.name == "fma2" and fma2.alias_of == "torch"
    assert fma2.rules == get_convention("torch").rules
    with pytest.raises(ArchtoolsError, match="unknown convention"):
        get_convention("deepspeeed")
    for conv in CONVENTIONS.values():
        assert conv.tool and conv.version and conv.mode in ("both", "eval", "train")
        for bug in conv.bugs:
            assert all("#" in r for r in bug.refs)


def test_training_counts_flow_through_the_tables() -> None:
    arch = SearchSpace.full().sample(1, rng=4)[0]
    ev, tr = arch_cost(arch, 64, 64), arch_cost(arch, 64, 64, training=True)
    assert tr.total_flops - ev.total_flops == 3 * tr.by_op()["batchnorm"] // 5
    th = arch_cost(arch, 64, 64, convention="thop", training=True)
    assert th.total_flops == arch_cost(arch, 64, 64, convention="thop").total_flops


def test_compare_explains_every_difference() -> None:
    arch = SearchSpace.full().sample(1, rng=5)[0]
    c = compare_dialects(arch, 96, 128, keypoints=11)
    ref = c.data["dialects"][0]
    assert ref["name"] == "fvcore" and ref["ratio"] == 1.0 and ref["differences"] == []
    assert len(c.data["dialects"]) == len(CONVENTIONS)
    for d in c.data["dialects"]:
        assert d["total_flops"] == arch_cost(arch, 96, 128, 11, d["name"]).total_flops
        assert sum(x["delta"] for x in d["differences"]) == d["total_flops"] - ref["total_flops"]
        by_op = arch_cost(arch, 96, 128, 11, d["name"]).by_op()
        assert all(d["by_op"][k] == v for k, v in by_op.items())
    q = c.data["quantities"]
    assert q["M"] == ref["by_op"]["conv"]


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    arch = SearchSpace.full().sample(1, rng=9)[0]
    p = tmp_path / "s.json"
    save_spec(ArchSpec.from_arch(arch, name="s", height=64, width=96, keypoints=9), p)
    return p


def test_cli_compare_json_and_md(spec_file: Path) -> None:
    res = runner.invoke(app, ["flops", str(spec_file), "--compare", "-f", "json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.output)
    assert [d["name"] for d in data["dialects"]] == list(CONVENTIONS)
    md = runner.invoke(app, ["flops", str(spec_file), "--compare", "-f", "md"])
    assert md.exit_code == 0 and "| thop |" in md.output.replace("`", "")


def test_cli_convention_option_and_conventions(spec_file: Path) -> None:
    arch = load_spec(spec_file).to_arch()
    for name in ("deepspeed", "fma2"):
        res = runner.invoke(app, ["flops", str(spec_file), "--convention", name, "-f", "json"])
        assert res.exit_code == 0, res.output
        assert (
            json.loads(res.output)["total_flops"]
            == arch_cost(arch, 64, 96, convention=name).total_flops
        )
    res = runner.invoke(app, ["conventions", "-f", "json"])
    assert res.exit_code == 0
    names = [d["name"] for d in json.loads(res.output)]
    assert names == convention_names()
    cols, rows, _ = conventions_table()
    assert len(rows) == len(names) and "known bugs" in cols
    bad = runner.invoke(app, ["flops", str(spec_file), "--convention", "nope"])
    assert isinstance(bad.exception, ArchtoolsError) and "unknown convention" in str(bad.exception)


def test_space_and_count_take_a_convention() -> None:
    res = runner.invoke(app, ["space", "-r", "64x64", "--convention", "thop", "-f", "json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["convention"] == "thop"


def test_compare_never_imports_torch(spec_file: Path) -> None:
    code = (
        "import sys; from archtools.cli.main import main; sys.argv = ['archtools', 'flops', "
        f"{str(spec_file)!r}, '--compare', '-f', 'json']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "print('torch' in sys.modules, file=sys.stderr)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stderr.strip().splitlines()[-1] == "False"

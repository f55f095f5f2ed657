"""``archtools bench train``: the sweep's and the throughput's mechanics at the smallest size."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from archtools.bench.train import VARIANTS, parse_variants, run_throughput
from archtools.cli.main import app, main
from archtools.errors import ArchtoolsError
from archtools.space import Arch, mask_from_names
from archtools.spec import ArchSpec, save_spec

SIZE = 32


@pytest.fixture(scope="module")
def spec(tmp_path_factory: pytest.TempPathFactory) -> Path:
    arch = Arch(tuple([mask_from_names(["k3_e1_g3"])] * 16), 0)
    path = tmp_path_factory.mktemp("spec") / "spec.json"
    save_spec(ArchSpec.from_arch(arch, name="tiny", height=SIZE, width=SIZE, keypoints=9), path)
    return path


def test_sweep_trains_each_variant_and_writes_the_report(spec: Path, tmp_path: Path) -> None:
    out = tmp_path / "train.md"
    args = ["bench", "train", "--spec", str(spec), "--runs", str(tmp_path / "runs"), "-o",
            str(out), "--variants", "default,constant", "--steps", "4", "--batch-size", "2",
            "--checkpoint-every", "2", "--test", "3", "--val-size", "4",
            "--format", "json"]  # fmt: skip
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert [r["variant"] for r in data["results"]] == ["default", "constant"]
    for r in data["results"]:
        assert [c["step"] for c in r["curve"]] == [2, 4]
        run = json.loads((tmp_path / "runs" / r["variant"] / "run.json").read_text())
        assert run["recipe"]["lr_schedule"] == ("constant" if r["variant"] == "constant"
                                                else "onecycle")  # fmt: skip
        assert r["best"]["step"] == run["best"]["step"]
    text = out.read_text()
    assert "| default | (the recipe) |" in text and "lr_schedule=constant" in text
    assert out.with_suffix(".png").stat().st_size > 0
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["centre_px"] > 0 and saved["test_scenes"] == 3
    # a second call reads the finished runs instead of training them again, and an extra
    # finished run (here the first variant's own directory) is read and scored the same way
    extra = tmp_path / "runs" / "default"
    again = CliRunner().invoke(app, [*args, "--extra-run", str(extra)])
    assert again.exit_code == 0, again.output
    second = json.loads(again.stdout)["results"]
    assert second[0]["curve"] == data["results"][0]["curve"]
    assert second[2]["variant"] == "default" and second[2]["curve"] == second[0]["curve"]
    assert second[2]["test_kp_err_px"] == pytest.approx(second[0]["test_kp_err_px"])
    bad = CliRunner().invoke(app, [*args, "--extra-run", str(tmp_path)])
    assert bad.exit_code != 0 and "not a training run directory" in str(bad.exception)


def test_throughput_times_bare_and_ours_in_turns(spec: Path) -> None:
    res = run_throughput(spec, batch_size=2, steps=2, repeat=1, options=("channels_last",))
    assert res["pairs"] == 2 and res["bare_s"] > 0 and res["archtools_s"] > 0
    assert res["ratio"] == pytest.approx(res["bare_s"] / res["archtools_s"], rel=0.01)
    assert res["options"]["channels_last"]["s"] > 0
    with pytest.raises(ArchtoolsError, match="unknown option"):
        run_throughput(spec, batch_size=2, steps=1, repeat=1, options=("fast",))


def test_variants_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_variants(" default , mse ") == ["default", "mse"]
    assert set(VARIANTS) >= {"default", "mse", "sigma2.5", "lr1e-3", "constant", "batch16"}
    with pytest.raises(ArchtoolsError, match="unknown variant 'x'"):
        parse_variants("default,x")
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "train", "--variants", "x", "--runs", str(tmp_path / "r"),
              "-o", str(tmp_path / "r.md")])  # fmt: skip
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "unknown variant 'x'" in err
    assert len(err.strip().splitlines()) == 1 and not list(tmp_path.iterdir())

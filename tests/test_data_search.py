"""``archtools search``, ``train`` and ``eval`` on tiny BOP and SPEED+ fixture sets.

The newcomer commands (``archtools search --data lm --layout bop --object 1 ...`` and the SPEED+
one) at 32 x 32, batch 2, 3 steps, with the smallest supernet (two candidates, one fusion);
a search stopped in step 3 and resumed gives the trace of the straight run (augmentation on,
loader workers in one run and not in the other).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from archtools.cli.main import app, main
from archtools.data.export import export_bop, export_speedplus
from archtools.data.synthetic import SyntheticDataset
from archtools.search.config import build_search_config
from archtools.search.loop import Hooks
from archtools.search.trainer import run_search

RES = "32x32"
RUN = ["--set", "num_threads=1", "--no-progress", "--batch-size", "2"]
TINY = [*RUN, "--set", "candidates=[k3_e1_g3, skip]", "--set", "fusions=[simple]"]


def _ok(args: list[str]) -> dict[str, Any]:
    res = CliRunner().invoke(app, [*args, "--format", "json"])
    assert res.exit_code == 0, res.output
    out: dict[str, Any] = json.loads(res.stdout[res.stdout.index("{") :])
    return out


@pytest.fixture(scope="module")
def bop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # 64 x 64 originals, cropped around the object to the 32 x 32 input
    return export_bop(SyntheticDataset(10, 64, 64, seed=0), tmp_path_factory.mktemp("d") / "lm")


@pytest.fixture(scope="module")
def speedplus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("d") / "speedplus"
    export_speedplus(SyntheticDataset(12, 64, 64, keypoints=11, seed=1), root, split="train")
    export_speedplus(SyntheticDataset(4, 64, 64, keypoints=11, seed=2), root, split="validation",
                     first_image=100)  # fmt: skip
    return root


def _search(out: Path, data: list[str], steps: int, *extra: str) -> dict[str, Any]:
    return _ok(["search", "--out", str(out), *data, "--resolution", RES, "--steps", str(steps),
                "--set", "checkpoint_every=2", *TINY, *extra])  # fmt: skip


class _Stop(Exception):
    pass


def _stop_at(step: int) -> Hooks:
    def after(s: int) -> None:
        if s == step:
            raise _Stop

    return Hooks(after_step=after)


@pytest.mark.slow
def test_bop_search_resume_train_eval(bop: Path, tmp_path: Path) -> None:
    data = ["--data", str(bop), "--layout", "bop", "--object", "1"]
    run = tmp_path / "search"
    summary = _search(run, data, 4, "--set", "data.num_workers=1")
    assert summary["status"] == "complete" and summary["steps_done"] == 4
    saved = yaml.safe_load((run / "config.yaml").read_text())["data"]
    assert (saved["layout"], saved["object"], saved["dir"]) == ("bop", 1, str(bop))
    assert (run / "final_spec.json").is_file() and (run / "gates.csv").is_file()
    # stopped in step 3 (the checkpoint is step 2's), resumed to 4, loading in-process: the
    # trace of the straight run, which loaded in a worker (augmentation on in both)
    cfg = build_search_config(yaml.safe_load((run / "config.yaml").read_text()))
    cfg.data.num_workers = 0
    part = tmp_path / "part"
    with pytest.raises(_Stop):
        run_search(cfg, part, hooks=_stop_at(3))
    run_search(cfg, part, resume=True)
    for name in ("gates.csv", "scalars.csv"):
        assert (part / name).read_bytes() == (run / name).read_bytes(), name
    spec = run / "final_spec.json"
    trained = tmp_path / "train"
    t = _ok(["train", str(spec), "--out", str(trained), *data, "--steps", "3", *RUN])
    assert t["status"] == "complete" and (trained / "model.pt").is_file()
    ev = _ok(["eval", str(spec), "--weights", str(trained / "model.pt"), *data])
    assert ev["summary"]["n"] == 10 and list(ev["per_object"]) == ["obj_000001"]
    assert 0.0 <= ev["summary"]["add_s_accuracy"] <= 1.0


@pytest.mark.slow
def test_speedplus_search_train_eval(speedplus: Path, tmp_path: Path) -> None:
    data = ["--data", str(speedplus), "--layout", "speedplus", "--subset", "0.5"]
    run = tmp_path / "search"
    summary = _search(run, data, 3, "--set", "keypoints=11")
    assert summary["status"] == "complete" and summary["keypoints"] == 11
    spec = run / "final_spec.json"
    trained = tmp_path / "train"
    _ok(["train", str(spec), "--out", str(trained), *data, "--steps", "3", *RUN])
    ev = _ok(["eval", str(spec), "--weights", str(trained / "model.pt"), "--data",
              str(speedplus), "--layout", "speedplus", "--split", "validation"])  # fmt: skip
    assert ev["summary"]["n"] == 4 and ev["summary"]["speed_n"] + ev["summary"]["failures"] == 4


def _refused(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as ex:
        main(args)
    assert ex.value.code == 2
    return capsys.readouterr().err


def test_bad_data_flags_are_named(
    bop: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = str(tmp_path / "r")
    err = _refused(["search", "--out", out, "--layout", "bop", "--steps", "1", *TINY], capsys)
    assert "layout 'bop' needs a data directory" in err
    err = _refused(["search", "--out", out, "--data", str(bop), "--layout", "speedplus",
                    "--object", "1", *TINY], capsys)  # fmt: skip
    assert "data.object selects BOP objects" in err
    err = _refused(["search", "--out", out, "--data", str(bop), "--layout", "bop",
                    "--set", "data.augment.rotat=3", *TINY], capsys)  # fmt: skip
    assert "data.augment.rotat" in err


def test_search_run_json_counts_the_skipped_items(tmp_path: Path) -> None:
    """A corrupt image under ``data.on_error: skip``: the search runs and run.json names it."""
    root = export_bop(SyntheticDataset(8, 64, 64, seed=3), tmp_path / "lm")
    bad = sorted((root / "test" / "000001" / "rgb").iterdir())[2]
    bad.write_bytes(b"not a png")
    run = tmp_path / "search"
    data = ["--data", str(root), "--layout", "bop", "--set", "data.on_error=skip"]
    assert _search(run, data, 2)["status"] == "complete"
    entry = json.loads((run / "run.json").read_text())["data"]
    skipped = [s for rank in entry["ranks"] for k in ("train", "val") for s in rank[k]["skipped"]]
    assert entry["skipped"] == 1 and bad.name in skipped[0]["source"]
    # the run's report lists it too
    res = CliRunner().invoke(app, ["report", str(run), "-o", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "data items skipped" in md and bad.name in md


def test_search_convention_flag_counts_the_budget_in_that_dialect(tmp_path: Path) -> None:
    """``--convention torch``: the config records it and the fitted spec meets the budget there."""
    from archtools.flops import arch_cost
    from archtools.spec import load_spec

    run = tmp_path / "search"
    summary = _search(run, [], 2, "--convention", "torch", "--budget-gflops", "0.004")
    assert yaml.safe_load((run / "config.yaml").read_text())["convention"] == "torch"
    spec = load_spec(run / "final_spec.json")
    flops = arch_cost(spec.to_arch(), 32, 32, spec.keypoints, "torch").total_flops
    assert summary["status"] == "complete" and flops <= 0.004e9

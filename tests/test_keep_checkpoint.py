"""What a finished run keeps of its checkpoint (``keep_checkpoint: last|weights|none``).

Real 2-step 32x32 searches and a 2-step training run; the sizes are those of the real files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from archtools.errors import ArchtoolsError
from archtools.search.checkpoint import last_checkpoint_path, load_checkpoint
from archtools.search.config import build_search_config, build_train_config
from archtools.search.loop import OPTIMIZER_KEYS
from archtools.search.train import train_network
from archtools.search.trainer import run_search
from archtools.spec import load_spec

TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "steps": 2, "candidates": ["k3_e1_g3", "skip"],
    "fusions": ["simple"],
}  # fmt: skip


def _summary(run: Path) -> dict[str, Any]:
    return dict(json.loads((run / "run.json").read_text()))


def test_a_finished_search_keeps_its_weights_only_by_default(tmp_path: Path) -> None:
    run = tmp_path / "run"
    result = run_search(build_search_config(TINY), run)
    kept = _summary(run)["checkpoint"]
    assert kept == result.summary["checkpoint"] and kept["keep"] == "weights"
    ck_path = last_checkpoint_path(run)
    assert kept["bytes_after"] == ck_path.stat().st_size < kept["bytes_before"]
    ck = load_checkpoint(ck_path)
    assert not any(k in ck for k in OPTIMIZER_KEYS) and ck["step"] == 2
    assert "state_dict" in ck and "arch" in ck  # the final weights and alphas
    again = run_search(build_search_config(TINY), run, resume=True)
    assert again.note is not None and "already complete" in again.note
    assert again.spec.compact_id() == load_spec(run / "final_spec.json").compact_id()


@pytest.mark.parametrize("keep", ["last", "none"])
def test_last_keeps_everything_and_none_removes_it(tmp_path: Path, keep: str) -> None:
    run = tmp_path / "run"
    run_search(build_search_config({**TINY, "keep_checkpoint": keep}), run)
    kept = _summary(run)["checkpoint"]
    ck_path = last_checkpoint_path(run)
    if keep == "last":
        assert kept["bytes_after"] == kept["bytes_before"] == ck_path.stat().st_size
        assert all(k in load_checkpoint(ck_path) for k in OPTIMIZER_KEYS)
    else:
        assert not ck_path.exists() and kept["bytes_after"] == 0 < kept["bytes_before"]
        assert kept["path"] is None
    again = run_search(build_search_config({**TINY, "keep_checkpoint": keep}), run, resume=True)
    assert again.note is not None and "already complete" in again.note


def test_a_trimmed_checkpoint_of_an_unfinished_run_is_refused(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run_search(build_search_config(TINY), run)
    summary = _summary(run)
    (run / "run.json").write_text(json.dumps({**summary, "status": "stopped"}))
    with pytest.raises(ArchtoolsError, match=r"no optimiser state.*--restart"):
        run_search(build_search_config(TINY), run, resume=True)


def test_a_finished_run_without_its_optimiser_state_is_not_extended(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run_search(build_search_config(TINY), run)
    with pytest.raises(ArchtoolsError, match=r"complete at step 2 and kept its weights only.*last"):
        run_search(build_search_config({**TINY, "steps": 3}), run, resume=True)
    kept = {**TINY, "keep_checkpoint": "last"}
    run_search(build_search_config(kept), tmp_path / "last")
    more = run_search(build_search_config({**kept, "steps": 3}), tmp_path / "last", resume=True)
    assert more.summary["steps_done"] == 3 and more.summary["resumed_from"] == [2]


def test_a_finished_training_run_keeps_its_weights_only(tmp_path: Path) -> None:
    from archtools.space import CANDIDATE_NAMES, Arch
    from archtools.spec import ArchSpec

    arch = Arch(tuple([1 << CANDIDATE_NAMES.index("k3_e1_g3")] * 16), 0)
    spec = ArchSpec.from_arch(arch, name="tiny", height=32, width=32, keypoints=9)
    cfg = build_train_config({"height": 32, "width": 32, "batch_size": 2, "train_size": 4,
                              "val_size": 2, "num_threads": 1, "progress": False,
                              "steps": 2})  # fmt: skip
    result = train_network(spec, cfg, tmp_path / "t")
    kept = result.summary["checkpoint"]
    assert kept["keep"] == "weights" and kept["bytes_after"] < kept["bytes_before"]
    ck = load_checkpoint(last_checkpoint_path(tmp_path / "t"))
    assert not any(k in ck for k in OPTIMIZER_KEYS) and "state_dict" in ck
    again = train_network(spec, cfg, tmp_path / "t", resume=True)
    assert again.note is not None and "already complete" in again.note

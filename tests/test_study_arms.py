"""The study's random arm, its untrained scores and its baselines (a real tiny study at 32x32)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from archtools.budget.sampler import BudgetSampler
from archtools.data.synthetic import SCENE_RANGES, SyntheticDataset
from archtools.flops import GFLOP, arch_cost
from archtools.pose.evaluate import evaluate_keypoints
from archtools.search import build_search_config
from archtools.spec import load_spec
from archtools.study import load_study_config
from archtools.study.launch import collect
from archtools.study.runner import (
    BASELINES_NAME,
    RANDOM_DIR,
    RUNS_DIR,
    centre_guess,
    run_study,
    study_test_scenes,
)

STUDY: dict[str, Any] = {
    "name": "arms",
    "gates": ["random", "polarized"],
    "budgets_gflops": [0.006],
    "seeds": [0, 1],
    "common": {"resolution": "32x32", "batch_size": 2, "val_size": 4, "num_threads": 1},
    "search": {
        "candidates": ["k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip"],
        "fusions": ["simple", "se"], "steps": 2, "checkpoint_every": 2,
    },
    "train": {"steps": 3, "checkpoint_every": 3},
    "eval": {"n": 4},
}  # fmt: skip


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict[str, Any]]]:
    d = tmp_path_factory.mktemp("arms")
    (d / "study.yaml").write_text(yaml.safe_dump(STUDY))
    cfg = load_study_config(d / "study.yaml")
    rows = run_study(cfg, d)
    collect(cfg, d)
    return d, rows


def test_random_arm_draws_uniformly_under_the_budget_and_trains(study: Any) -> None:
    d, rows = study
    rand = [r for r in rows if r["gate"] == "random"]
    assert [r["seed"] for r in rand] == [0, 1] and all(r["arm"] == "random" for r in rand)
    cfg = build_search_config({**STUDY["common"], **STUDY["search"], "budget_gflops": 0.006})
    held = cfg.space()
    for r in rand:
        spec = load_spec(d / RUNS_DIR / r["run"] / RANDOM_DIR / "final_spec.json")
        arch = spec.to_arch()
        assert held.contains(arch)
        cost = arch_cost(arch, 32, 32, 9).total_flops
        assert cost == r["fitted_flops"] <= int(0.006 * GFLOP) and r["meets_budget"]
        # the draw is the sampler's, seeded by the run's seed
        sampler = BudgetSampler(held, int(np.floor(0.006 * GFLOP)), 32, 32, 9)
        got = sampler.sample(1, rng=np.random.default_rng([r["seed"], 0x52414E44]))
        assert tuple(int(m) for m in got.masks[0]) == arch.masks
        assert int(got.fusions[0]) == arch.fusion
        assert r["expected_gflops"] is None and r["train_steps"] == 3
        assert (d / RUNS_DIR / r["run"] / "train" / "model.pt").is_file()
    assert rand[0]["compact_id"] != rand[1]["compact_id"]


def test_rows_carry_untrained_scores_and_baselines_are_written(study: Any) -> None:
    d, rows = study
    assert all(r["untrained_px"] is not None and r["untrained_px"] > 0 for r in rows)
    base = json.loads((d / BASELINES_NAME).read_text())
    assert base["n"] == 4 and base["untrained_runs"] == len(rows)
    assert base["untrained_px"] == pytest.approx(np.mean([r["untrained_px"] for r in rows]))
    scenes = list(SyntheticDataset(4, 32, 32, first=SCENE_RANGES["test"]))
    centre = np.array([15.5, 15.5])
    direct = evaluate_keypoints(scenes, [np.tile(centre, (9, 1))] * 4).summary()
    assert base["centre_px"] == pytest.approx(direct["keypoint_error_px"])
    assert base["centre_add_s"] == direct["add_s_accuracy"]
    report = (d / "report.md").read_text()
    assert "random" in report and "centre" in report.lower()


def test_test_scenes_come_from_the_test_range() -> None:
    cfg = load_study_config_from(STUDY)
    scenes = study_test_scenes(cfg, 32, 32, 9)
    assert [s.name for s in scenes] == [
        f"synthetic/0/{SCENE_RANGES['test'] + i}" for i in range(4)
    ]
    g = centre_guess(list(scenes), 0.1)
    assert g["n"] == 4 and g["keypoint_error_px"] > 0


def load_study_config_from(data: dict[str, Any]) -> Any:
    from archtools.study.config import StudyConfig

    return StudyConfig.model_validate(data)

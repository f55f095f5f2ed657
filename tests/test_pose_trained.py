"""End to end: a network trained briefly on synthetic data beats a random one (real CLI runs,
each its own process: warm forks, tests/warm.py)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from warm import CLI, run_code

from archtools.data.synthetic import write_descriptor
from archtools.space import Arch, mask_from_names
from archtools.spec import ArchSpec, save_spec

SIZE = 64
TRAIN_STEPS = 150


def _cli(*args: str) -> str:
    res = run_code(CLI, *args)
    assert res.returncode == 0, res.stderr
    return res.stdout


@pytest.mark.slow
def test_trained_network_beats_random_init(tmp_path: Path) -> None:
    arch = Arch(tuple([mask_from_names(["k3_e1_g3"])] * 16), 0)
    spec = tmp_path / "spec.json"
    save_spec(ArchSpec.from_arch(arch, name="tiny", height=SIZE, width=SIZE, keypoints=9), spec)
    data = tmp_path / "val"
    write_descriptor(data, n=16, height=SIZE, width=SIZE, keypoints=9, seed=123)  # unseen seed
    run = tmp_path / "run"
    _cli(
        "train",
        str(spec),
        "--out",
        str(run),
        "--steps",
        str(TRAIN_STEPS),
        "--batch-size",
        "8",
        "--no-progress",
        "--set",
        "num_threads=1",
    )
    model = run / "model.pt"
    trained = json.loads(
        _cli("eval", str(spec), "--weights", str(model), "--data", str(data), "--format", "json")
    )
    random = json.loads(
        _cli("eval", str(spec), "--random-init", "--data", str(data), "--format", "json")
    )
    t, r = trained["summary"], random["summary"]
    assert t["n"] == r["n"] == 16
    # keypoints first: what the network is trained for; then the 2D projection of the pose
    assert t["keypoint_error_px"] < 0.6 * r["keypoint_error_px"]
    assert t["projection_2d_px"] < r["projection_2d_px"]

"""The ``thop`` dialect against thop 0.1.1's recorded counts (it cannot share an environment
with ultralytics-thop, which ``tests/test_dialects.py`` runs live).

The counts were recorded by ``tests/data/record_thop011.py`` running the real thop 0.1.1 on
the same cases as the live proofs (``archtools.verify.PROOF_*``).
"""

from __future__ import annotations

import json
from pathlib import Path

from archtools.flops import arch_cost, space_costs
from archtools.space import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES
from archtools.verify import PROOF_EVAL_SIZES, PROOF_LAYERS, PROOF_TRAIN_SIZES, proof_archs

DATA = json.loads(Path(__file__).with_name("data").joinpath("thop-0.1.1-counts.json").read_text())


def _analytic(path: str, h: int, w: int, training: bool) -> int:
    sc = space_costs(h, w, DATA["keypoints"], "thop", training)
    if path in ("stem", "head"):
        return sc.stem_flops if path == "stem" else sc.head_flops
    if path.startswith("fusion.options."):
        return int(sc.fusion_flops[FUSION_NAMES.index(path.rsplit(".", 1)[1])])
    _, i, _, name = path.split(".")
    return int(sc.candidate_flops[int(i), CANDIDATE_NAMES.index(name)])


def test_recorded_cases_are_the_live_cases() -> None:
    assert DATA["version"].startswith("0.1.1")
    assert tuple(DATA["layers"]) == PROOF_LAYERS
    parts = [
        (c["height"], c["width"], c["training"]) for c in DATA["cases"] if c["kind"] == "parts"
    ]
    expected = [(*hw, False) for hw in PROOF_EVAL_SIZES] + [(*hw, True) for hw in PROOF_TRAIN_SIZES]
    assert parts == expected
    ids = {c["id"] for c in DATA["cases"] if c["kind"] == "network"}
    assert ids == {a.compact_id() for a in proof_archs()}


def test_every_recorded_part_equals_the_analytic_count() -> None:
    for case in DATA["cases"]:
        if case["kind"] != "parts":
            continue
        h, w, tr = case["height"], case["width"], case["training"]
        assert len(case["counts"]) == 19 * len(PROOF_LAYERS) + 6
        for path, measured in case["counts"].items():
            assert _analytic(path, h, w, tr) == measured, (path, h, w, tr)


def test_every_recorded_network_equals_the_analytic_count() -> None:
    for case in DATA["cases"]:
        if case["kind"] == "network":
            arch = Arch.from_compact_id(case["id"])
            h, w, tr = case["height"], case["width"], case["training"]
            cost = arch_cost(arch, h, w, DATA["keypoints"], "thop", tr)
            assert cost.total_flops == case["count"], case["id"]

"""archtools.nn.backend.choose_impl: the rule, from explicit device, dtype and CPU features.

The CPU features and the availability of the native kernels are arguments, so each case
states the machine it describes; nothing here depends on the CPU the tests run on except the
last test, which builds a supernet from a real choice.
"""

from __future__ import annotations

import json
import re
import typing
from pathlib import Path

import pytest
import torch

from archtools.errors import ArchtoolsError
from archtools.nn.backend import (
    ALIASES,
    IMPLS,
    MEASURED,
    ImplChoice,
    choose_impl,
    feature_set,
    measured_faster,
    measured_verdict,
)
from archtools.nn.fused.layer import FastMixedLayer
from archtools.nn.supernet import Supernet
from archtools.search.config import SearchConfig, build_search_config

AVX512 = frozenset({"sse2", "avx", "avx2", "avx512f"})
AVX2 = frozenset({"sse2", "avx", "avx2"})
OLD = frozenset({"sse2"})


def test_gpu_is_naive_unless_fused_is_requested() -> None:
    for dev in ("cuda", "cuda:1", torch.device("meta")):
        c = choose_impl(dev, cpu_features=AVX512, native_available=True)
        assert (c.impl, c.native, c.isa) == ("naive", False, None)
        assert "never been measured faster" in c.reason
    asked = choose_impl("cuda", requested="fused", native_available=True)
    assert (asked.impl, asked.native) == ("fused", False)  # the native kernels are CPU code
    assert "CPU code" in asked.reason


@pytest.mark.parametrize(
    ("features", "size", "impl", "isa"),
    [
        (AVX512, (128, 128), "fused", "avx512"),  # measured 3.0-3.6x
        (AVX512, (512, 512), "naive", None),  # never measured that large
        (AVX2, (64, 64), "fused", "avx2"),  # the whole search step measured faster
        (AVX2, (96, 96), "fused", "avx2"),
        (AVX2, (100, 100), "naive", None),  # the nearest size above, 112x112, was not faster
        (AVX2, (128, 128), "naive", None),  # the whole search step measured slower
        (AVX2, (256, 256), "naive", None),  # larger than a size measured slower
        (OLD, (64, 64), "naive", None),  # never measured
    ],
)
def test_cpu_with_native_kernels(
    features: frozenset[str], size: tuple[int, int], impl: str, isa: str | None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.delenv("ARCHTOOLS_NATIVE_ISA", raising=False)  # the environment, not code
    c = choose_impl("cpu", torch.float32, cpu_features=features, native_available=True,
                    size=size)  # fmt: skip
    assert (c.impl, c.isa) == (impl, isa)
    assert c.native == (impl == "fused")
    verdict = measured_verdict(feature_set(features), True, size)
    assert verdict.fused == (impl == "fused")
    assert verdict.why in c.reason
    if verdict.basis is not None:
        assert verdict.basis.figure in c.reason


def test_the_rule_follows_the_table_at_every_measured_size() -> None:
    """At each size measured and between them, auto is fused exactly when no measurement at
    that size or smaller was slower and every one at the nearest measured size at or above
    it was faster."""
    for m in MEASURED:
        rows = [r for r in MEASURED if (r.cpu, r.native, r.amp) == (m.cpu, m.native, m.amp)]
        for side in (m.size, m.size - 1, m.size // 2):
            slower = any(r.size <= side and r.speedup <= 1 for r in rows)
            nearest = min(r.size for r in rows if r.size >= side)
            faster = all(r.speedup > 1 for r in rows if r.size == nearest)
            v = measured_verdict(m.cpu, m.native, (side, side), m.amp)
            assert v.fused == (faster and not slower), (m, side)
        if m.speedup <= 1:  # a size measured slower is never fused, nor anything larger
            assert not measured_verdict(m.cpu, m.native, m.size, m.amp).fused
            assert not measured_verdict(m.cpu, m.native, m.size - 1, m.amp).fused
            assert not measured_verdict(m.cpu, m.native, 2 * m.size, m.amp).fused


def test_size_is_compared_by_pixels_and_none_needs_every_size_faster() -> None:
    # 96x96 has as many pixels as 72x128: the same verdict
    assert measured_verdict("avx2", True, (72, 128)) == measured_verdict("avx2", True, 96)
    no_size = measured_verdict("avx2", True)
    rows = [m for m in MEASURED if (m.cpu, m.native, m.amp) == ("avx2", True, "off")]
    assert no_size.fused == all(m.speedup > 1 for m in rows)
    assert measured_verdict("avx512", True).fused == all(
        m.speedup > 1 for m in MEASURED if (m.cpu, m.native, m.amp) == ("avx512", True, "off")
    )


def test_autocast_has_its_own_measurements() -> None:
    bf16 = [m for m in MEASURED if m.amp == "bf16"]
    assert bf16, "the bf16 whole-step figures are part of the table"
    for m in bf16:
        c = choose_impl("cpu", cpu_features=AVX2 if m.cpu == "avx2" else AVX512,
                        native_available=m.native, size=(m.size, m.size), amp="bf16")  # fmt: skip
        assert (c.impl == "fused") == (m.speedup > 1) and "amp bf16" in c.reason
    # an autocast mode never measured on this CPU: naive
    c = choose_impl("cpu", cpu_features=AVX512, native_available=True, size=(64, 64), amp="bf16")
    assert c.impl == "naive" and "not measured" in c.reason


def test_cpu_without_native_kernels_follows_the_measurement() -> None:
    for features in (AVX512, AVX2, OLD):
        for size in ((64, 64), (128, 128)):
            c = choose_impl("cpu", cpu_features=features, native_available=False, size=size)
            assert not c.native and c.isa is None
            hit = measured_faster(feature_set(features), False, size)
            assert c.impl == ("fused" if hit is not None else "naive"), (features, c)


def test_avx2_build_on_an_avx512_cpu_counts_as_avx2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARCHTOOLS_NATIVE_ISA", "avx2")  # the -mno-avx512f build
    for size in ((64, 64), (128, 128)):
        c = choose_impl("cpu", cpu_features=AVX512, native_available=True, size=size)
        assert c.impl == ("fused" if measured_faster("avx2", True, size) else "naive")
        assert "CPU avx2" in c.reason


def test_float64_and_unmeasured_modes_pick_naive() -> None:
    c = choose_impl("cpu", torch.float64, cpu_features=AVX512, native_available=True)
    assert c.impl == "naive" and "float32" in c.reason
    c = choose_impl("cpu", activations="all", cpu_features=AVX512, native_available=True)
    assert c.impl == "naive" and "activations=lean" in c.reason
    asked = choose_impl("cpu", torch.float64, "fused", cpu_features=AVX512, native_available=True)
    assert (asked.impl, asked.native) == ("fused", False)


def test_requests_and_aliases() -> None:
    assert choose_impl("cpu", requested="naive", native_available=True).impl == "naive"
    old = choose_impl("cpu", requested="fast", cpu_features=OLD, native_available=True)
    assert (old.impl, old.requested, old.native) == ("fused", "fused", True)
    with pytest.raises(ArchtoolsError, match="impl must be one of auto, naive, fused, fast"):
        choose_impl("cpu", requested="quick")
    d = old.as_dict()
    assert set(d) == {"impl", "native", "isa", "reason", "requested", "device"}
    assert d["device"] == "cpu"


def test_measurement_table_is_complete_and_each_row_is_in_its_report() -> None:
    assert {(m.cpu, m.native) for m in MEASURED} >= {("avx512", True), ("avx2", True),
                                                     ("avx2", False)}  # fmt: skip
    root = Path(__file__).resolve().parents[1]
    for m in MEASURED:
        assert m.speedup > 0 and m.command and m.amp in ("off", "bf16")
        reports = re.findall(r"reports/[\w./-]+\.md", m.where)
        assert reports, m
        text = "".join((root / r).read_text() for r in reports)
        assert f"{m.speedup:.2f}" in text, (m, reports)  # the figure is the report's
        # where the bench wrote its figures beside the report, the row is their lowest ratio
        lows, all_runs = [], []
        for r in reports:
            figures = root / Path(r).with_suffix(".json")
            if figures.is_file():
                got = json.loads(figures.read_text())["impl"]["speedups"].get(f"{m.size}-{m.amp}")
                if got is not None:
                    runs = got.get("runs", [got])
                    lows += [min(x["speedup"], x["speedup_pairs"]) for x in runs]
                    all_runs += runs
        if lows:
            assert round(min(lows), 2) == m.speedup, (m, lows)
            # and the figure's range is the runs' range (ratios and paired ratios)
            highs = [max(x["speedup"], x["speedup_pairs"]) for x in all_runs]
            assert m.figure.startswith(f"{min(lows):.2f}-{max(highs):.2f}x"), (m, highs)


def test_config_accepts_the_impl_names() -> None:
    field = SearchConfig.model_fields["impl"]
    assert set(typing.get_args(field.annotation)) == set(IMPLS)
    assert field.default == "auto"
    for old, new in ALIASES.items():
        assert build_search_config({}, {"impl": old}).impl == new
    with pytest.raises(ArchtoolsError, match="impl"):
        build_search_config({}, {"impl": "quick"})


def test_supernet_takes_a_choice() -> None:
    c = choose_impl("cpu", requested="fused", native_available=False)
    sn = Supernet(9, allowed=["k3_e1_g3", "skip"], impl=c)
    assert sn.choice is c and sn.impl == "fused"
    layer = sn.net.layers[0]
    assert isinstance(layer, FastMixedLayer) and layer.options.native is False
    naive = Supernet(9, allowed=["k3_e1_g3", "skip"], impl=ImplChoice(
        "naive", False, None, "test", "naive", "cpu"))  # fmt: skip
    assert not isinstance(naive.net.layers[0], FastMixedLayer)
    auto = Supernet(9, allowed=["k3_e1_g3", "skip"], device="cuda")  # chosen for a GPU
    assert auto.impl == "naive" and auto.choice.device == "cuda"

"""archtools.nn.backend.choose_impl: the rule, from explicit device, dtype and CPU features.

The CPU features and the availability of the native kernels are arguments, so each case
states the machine it describes; nothing here depends on the CPU the tests run on except the
last test, which builds a supernet from a real choice.
"""

from __future__ import annotations

import typing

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
    ("features", "native", "impl", "isa"),
    [
        (AVX512, True, "fused", "avx512"),  # measured 3.0-3.6x
        (AVX2, True, "fused", "avx2"),  # measured 1.22x (bench) and 1.75x (search)
        (OLD, True, "naive", None),  # never measured
    ],
)
def test_cpu_with_native_kernels(
    features: frozenset[str], native: bool, impl: str, isa: str | None,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.delenv("ARCHTOOLS_NATIVE_ISA", raising=False)  # the environment, not code
    c = choose_impl("cpu", torch.float32, cpu_features=features, native_available=native)
    assert (c.impl, c.isa) == (impl, isa)
    assert c.native == (impl == "fused")
    expected = measured_faster(feature_set(features), True)
    assert (expected is not None) == (impl == "fused")
    if expected is not None:
        assert expected.figure in c.reason


def test_cpu_without_native_kernels_follows_the_measurement() -> None:
    for features in (AVX512, AVX2, OLD):
        c = choose_impl("cpu", cpu_features=features, native_available=False)
        assert not c.native and c.isa is None
        hit = measured_faster(feature_set(features), False)
        assert c.impl == ("fused" if hit is not None else "naive"), (features, c)


def test_avx2_build_on_an_avx512_cpu_counts_as_avx2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARCHTOOLS_NATIVE_ISA", "avx2")  # the -mno-avx512f build
    c = choose_impl("cpu", cpu_features=AVX512, native_available=True)
    assert (c.impl, c.isa) == ("fused", "avx2")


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


def test_measurement_table_is_complete() -> None:
    assert {(m.cpu, m.native) for m in MEASURED} >= {("avx512", True), ("avx2", True),
                                                     ("avx2", False)}  # fmt: skip
    for m in MEASURED:
        assert m.speedup > 0 and m.command and "reports/bench-supernet.md" in m.where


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

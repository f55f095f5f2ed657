"""archtools.nn.backend.choose_impl: requests, the measured ``auto`` rule, the verdict cache.

The CPU features, the native kernels' availability and the timed steps (a
:class:`~archtools.nn.backend.Probe`) are arguments, so each case states what it describes;
the cache tests use a directory of their own (``ARCHTOOLS_CACHE_DIR``), never the user's.
"""

from __future__ import annotations

import json
import typing
from pathlib import Path

import pytest
import torch

from archtools.errors import ArchtoolsError
from archtools.nn import backend
from archtools.nn.backend import (
    ALIASES,
    IMPLS,
    ImplChoice,
    Probe,
    cache_dir,
    cache_path,
    choose_impl,
    machine_fingerprint,
    read_cached,
    write_cached,
)
from archtools.nn.fused.layer import FastMixedLayer
from archtools.nn.supernet import Supernet
from archtools.search.config import SearchConfig, build_search_config

AVX512 = frozenset({"sse2", "avx", "avx2", "avx512f"})
AVX2 = frozenset({"sse2", "avx", "avx2"})
OLD = frozenset({"sse2"})
FAST_FUSED = Probe((2.0, 2.4), (1.0, 1.2))
SLOW_FUSED = Probe((1.0, 1.1), (1.5, 1.6))


def test_gpu_is_naive_unless_fused_is_requested() -> None:
    for dev in ("cuda", "cuda:1", torch.device("meta")):
        c = choose_impl(dev, cpu_features=AVX512, native_available=True, probe=FAST_FUSED)
        assert (c.impl, c.native, c.isa) == ("naive", False, None)
        assert "not measured there" in c.reason
    asked = choose_impl("cuda", requested="fused", native_available=True)
    assert (asked.impl, asked.native) == ("fused", False)  # the native kernels are CPU code
    assert "CPU code" in asked.reason


@pytest.mark.parametrize(("probe", "impl"), [(FAST_FUSED, "fused"), (SLOW_FUSED, "naive")])
def test_auto_takes_the_faster_median_step(probe: Probe, impl: str) -> None:
    for features, native in ((AVX2, True), (AVX512, True), (OLD, False)):
        c = choose_impl("cpu", cpu_features=features, native_available=native, probe=probe)
        assert c.impl == impl and c.requested == "auto"
        assert c.native == (native and impl == "fused")
        assert c.probe == probe.as_dict()  # run.json's figures
        naive, fused = probe.step_s("naive"), probe.step_s("fused")
        assert naive is not None and fused is not None
        assert f"naive {naive:.3g} s/step" in c.reason and f"fused {fused:.3g} s/step" in c.reason


def test_probe_figures() -> None:
    p = Probe((3.0, 1.0, 2.0), (1.0,), errors={})
    assert p.step_s("naive") == 2.0 and p.faster == "fused" and p.speedup == 2.0
    failed = Probe((1.0,), (), errors={"fused": "RuntimeError: out of memory"})
    assert failed.faster == "naive" and failed.speedup is None
    c = choose_impl("cpu", native_available=True, probe=failed)
    assert c.impl == "naive" and "fused failed: RuntimeError" in c.reason
    assert Probe((), (1.0,)).faster == "fused"


def test_nothing_measured_float64_and_requests() -> None:
    c = choose_impl("cpu", cpu_features=AVX2, native_available=True)
    assert c.impl == "naive" and "nothing measured" in c.reason and c.probe is None
    c = choose_impl("cpu", torch.float64, cpu_features=AVX512, native_available=True,
                    probe=FAST_FUSED)  # fmt: skip
    assert c.impl == "naive" and "float32" in c.reason
    asked = choose_impl("cpu", torch.float64, "fused", cpu_features=AVX512, native_available=True)
    assert (asked.impl, asked.native) == ("fused", False)
    assert choose_impl("cpu", requested="naive", probe=FAST_FUSED).impl == "naive"
    old = choose_impl("cpu", requested="fast", cpu_features=OLD, native_available=True)
    assert (old.impl, old.requested, old.native) == ("fused", "fused", True)
    with pytest.raises(ArchtoolsError, match="impl must be one of auto, naive, fused, fast"):
        choose_impl("cpu", requested="quick")
    assert set(old.as_dict()) == {"impl", "native", "isa", "reason", "requested", "device",
                                  "probe"}  # fmt: skip


def test_avx2_build_on_an_avx512_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ARCHTOOLS_NATIVE_ISA", "avx2")  # the -mno-avx512f build
    c = choose_impl("cpu", cpu_features=AVX512, native_available=True, probe=FAST_FUSED)
    assert (c.impl, c.isa) == ("fused", "avx2")


def test_no_table_of_figures_in_the_code() -> None:
    assert not hasattr(backend, "MEASURED")


def test_cache_dir_follows_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ARCHTOOLS_CACHE_DIR", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c" / "impl"
    monkeypatch.delenv("ARCHTOOLS_CACHE_DIR")
    assert cache_dir() == Path.home() / ".cache" / "archtools" / "impl"


def test_cache_round_trip_and_what_it_refuses(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ARCHTOOLS_CACHE_DIR", str(tmp_path))
    machine, shape = machine_fingerprint(2), {"height": 64, "batch_size": 4}
    assert read_cached(machine, shape) is None
    path = write_cached(machine, shape, FAST_FUSED)
    assert path == cache_path(machine, shape) and path.parent == tmp_path / "impl"
    got = read_cached(machine, shape)
    assert got is not None and got.cached and got.cache_file == str(path)
    assert (got.naive_s, got.fused_s, got.faster) == (FAST_FUSED.naive_s, FAST_FUSED.fused_s,
                                                      "fused")  # fmt: skip
    # another thread count, torch or shape is another verdict
    assert read_cached({**machine, "threads": 1}, shape) is None
    assert read_cached({**machine, "torch": "0.0"}, shape) is None
    assert read_cached(machine, {**shape, "batch_size": 8}) is None
    # a damaged, edited or oversized file counts as none (the run times again)
    doc = json.loads(path.read_text())
    for bad in ("{oops", json.dumps({**doc, "naive_s": ["x"]}), json.dumps({**doc, "shape": {}}),
                json.dumps({**doc, "format": "other/1"}), json.dumps(doc) + " " * (1 << 16)):
        path.write_text(bad)
        assert read_cached(machine, shape) is None
    # a cache that cannot be written leaves the run alone
    monkeypatch.setenv("ARCHTOOLS_CACHE_DIR", str(path))  # a file, not a directory
    assert write_cached(machine, shape, FAST_FUSED) is None


def test_fingerprint_names_the_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    fp = machine_fingerprint()
    assert fp["threads"] == torch.get_num_threads() and fp["torch"] == torch.__version__
    assert fp["cpu"] and len(fp["features"]) == 16
    monkeypatch.setenv("ARCHTOOLS_NATIVE", "0")
    assert machine_fingerprint()["native"].startswith("off")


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

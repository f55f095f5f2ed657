"""Deployment: ONNX export equality per candidate and fusion, the whole-network export and its
metadata, failures naming the part, latency tables (keys, predicted = sum, as a cost table in
the budget fit), the foreign-machine warning, and the CLI's errors. Tiny sizes (32x32)."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")

from archtools.budget.fit import exact_flops, fit_to_budget
from archtools.cli.main import app
from archtools.deploy.compose import PartModels
from archtools.deploy.export import (
    ATOL,
    RTOL,
    export_network,
    export_spec,
    read_metadata,
)
from archtools.deploy.latency import Protocol, measure_spec
from archtools.deploy.parts import FusionPart, fusion_inputs
from archtools.deploy.runtime import onnx_bytes, ort_run, ort_session
from archtools.deploy.table import build_table
from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.flops import arch_cost
from archtools.flops.latency_table import (
    ForeignTableWarning,
    LatencyTable,
    arch_ns,
    table_keys,
)
from archtools.flops.machine import machine_info, machine_line
from archtools.nn import Network, make_block, make_fusion
from archtools.pose.model import load_network
from archtools.space import LAYERS, SearchSpace, propagate
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FULL_MASK, FUSION_NAMES
from archtools.spec import ArchSpec, save_spec

SIZE = 32
TINY = Protocol(warmup=0, min_runs=1, max_runs=2, max_seconds=0.01)
SKIP = 1 << CANDIDATE_NAMES.index("skip")
runner = CliRunner()


def _close(got: np.ndarray, ref: np.ndarray) -> None:
    scale = float(np.abs(ref).max())
    assert got.shape == ref.shape
    assert float(np.abs(got - ref).max()) <= ATOL + RTOL * scale


@pytest.mark.parametrize("name", CANDIDATE_NAMES)
def test_every_candidate_exports_equal(name: str) -> None:
    # a stride-2 layer with a projecting skip and a stride-1 layer with the residual
    for layer, ls in ((LAYERS[1], propagate(SIZE, SIZE).layers[1]),
                      (LAYERS[3], propagate(SIZE, SIZE).layers[3])):  # fmt: skip
        torch.manual_seed(layer.index)
        blk = make_block(name, layer).eval()
        x = torch.randn(1, layer.cin, *ls.in_hw)
        model, used, _ = onnx_bytes(blk, (x,), exporter="torchscript")
        with torch.no_grad():
            _close(ort_run(ort_session(model), (x,))[0], blk(x).numpy())
        assert used == "torchscript"


@pytest.mark.parametrize("fusion", FUSION_NAMES)
def test_every_fusion_exports_equal(fusion: str) -> None:
    torch.manual_seed(0)
    mod = FusionPart(make_fusion(fusion)).eval()
    xs = fusion_inputs(propagate(SIZE, SIZE), 1, torch.Generator().manual_seed(1))
    model, _, _ = onnx_bytes(mod, xs, exporter="torchscript")
    with torch.no_grad():
        _close(ort_run(ort_session(model), xs)[0], mod(*xs).numpy())


def _small_spec() -> ArchSpec:
    masks = [SKIP] * 16
    masks[3] = 0b101 | SKIP  # three candidates summed on an identity layer
    masks[8] = 1 << 17
    return ArchSpec.from_arch(Arch(tuple(masks), 3), name="small", height=SIZE, width=SIZE)


@pytest.mark.slow  # dynamo takes 15-45 s here, loaded
def test_export_spec_dynamo_metadata_and_check(tmp_path: Path) -> None:
    spec = _small_spec()
    out = tmp_path / "net.onnx"
    r = export_spec(spec, out, dynamic_batch=True)
    assert r.exporter in ("dynamo", "torchscript") and r.check is not None and r.check.ok
    meta = read_metadata(out)
    cost = arch_cost(spec.to_arch(), SIZE, SIZE, spec.keypoints)
    assert meta["archtools.compact_id"] == spec.compact_id()
    assert int(meta["archtools.flops"]) == cost.total_flops
    assert meta["archtools.resolution"] == f"{SIZE}x{SIZE}"
    # the dynamic batch runs at batch 2 and equals PyTorch
    x = torch.randn(2, 3, SIZE, SIZE)
    net, _ = load_network(spec, None, seed=0)
    with torch.no_grad():
        _close(ort_run(ort_session(out.read_bytes()), (x,))[0], net(x).numpy())


def test_export_torchscript(tmp_path: Path) -> None:
    spec = _small_spec()
    r = export_spec(spec, tmp_path / "net.pt", fmt="torchscript")
    assert r.check is not None and r.check.ok and r.check.runtime == "torchscript"
    extra = {"archtools.json": ""}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated in 2.13
        loaded = torch.jit.load(str(tmp_path / "net.pt"), _extra_files=extra)
    assert json.loads(extra["archtools.json"])["archtools.compact_id"] == spec.compact_id()
    assert loaded(torch.zeros(1, 3, SIZE, SIZE)).shape[1] == spec.keypoints


class _Unexportable(torch.nn.Module):
    """histc has no ONNX conversion in either exporter."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + torch.histc(x, bins=4).sum()


def test_export_failure_names_the_part(tmp_path: Path) -> None:
    spec = _small_spec()
    net = Network(spec.to_arch(), spec.keypoints)
    net.layers[8].blocks["k7_e6_g5"] = _Unexportable()
    out = tmp_path / "bad.onnx"
    with pytest.raises(ArchtoolsFailure, match=r"failed in layer 8 candidate k7_e6_g5: .*histc"):
        export_network(net, spec, out, height=SIZE, width=SIZE, exporter="torchscript")
    assert not out.exists()


def test_composed_network_equals_pytorch() -> None:
    arch = _small_spec().to_arch()
    pm = PartModels(SIZE, SIZE, 9)
    model = pm.network(arch)
    net = Network(arch, 9).eval()
    s = pm.shapes
    from archtools.flops.latency_table import candidate_key, fusion_key, head_key, stem_key

    net.stem.load_state_dict(pm.modules[stem_key(s)].state_dict())
    for ls in s.layers:
        for name, blk in net.layers[ls.layer.index].blocks.items():
            blk.load_state_dict(pm.modules[candidate_key(ls, name)].state_dict())
    fusion = pm.modules[fusion_key(arch.fusion, s)]
    net.fusion.load_state_dict(fusion.fusion.state_dict())  # type: ignore[union-attr]
    net.head.load_state_dict(pm.modules[head_key(s, 9)].state_dict())
    x = torch.randn(1, 3, SIZE, SIZE)
    with torch.no_grad():
        _close(ort_run(ort_session(model.SerializeToString()), (x,))[0], net(x).numpy())


@pytest.fixture(scope="module")
def torch_table() -> LatencyTable:
    return build_table(SIZE, SIZE, 9, "torch", protocol=TINY, additivity=1)


def test_table_keys_roundtrip_and_machine(torch_table: LatencyTable, tmp_path: Path) -> None:
    assert set(torch_table.entries) == set(table_keys(SIZE, SIZE, 9))
    assert all(e.median_ms >= 0 and e.count >= 1 for e in torch_table.entries.values())
    assert torch_table.machine == machine_info("torch", 1)
    assert len(torch_table.extra["additivity"]) == 1
    path = tmp_path / "lut.json"
    torch_table.save(str(path))
    back = LatencyTable.load(str(path))
    assert back.entries == torch_table.entries and back.machine == torch_table.machine


def test_predicted_is_the_table_sum(torch_table: LatencyTable) -> None:
    costs = torch_table.to_costs()
    for arch in [*SearchSpace.full().sample(5, rng=1), _small_spec().to_arch()]:
        parts = torch_table.part_ms(arch)
        assert torch_table.predict_ms(arch) == pytest.approx(sum(parts.values()), abs=1e-4)
        # the budget code's exact sum over the same cost table is the prediction
        assert exact_flops(costs, arch) == arch_ns(costs, arch) == torch_table.predict_ns(arch)


def test_budgeted_fit_on_a_latency_table(torch_table: LatencyTable) -> None:
    costs = torch_table.to_costs()
    full = Arch((FULL_MASK,) * 16, 3)
    rng = np.random.default_rng(0)
    w, p = rng.uniform(0.5, 1.0, (16, 19)), np.array([0.1, 0.2, 0.3, 0.4])
    budget = int(0.3 * torch_table.predict_ns(full))
    fit = fit_to_budget(full, w, p, budget, costs)
    assert fit.fits and torch_table.predict_ns(fit.arch) == fit.flops <= budget
    assert fit.thresholded_flops == torch_table.predict_ns(full) > budget


def test_foreign_table_warns_naming_both_machines(torch_table: LatencyTable) -> None:
    here = machine_info("torch", 1)
    foreign = replace(torch_table, machine={**here, "cpu": "Some Other CPU 9000"})
    with pytest.warns(ForeignTableWarning, match=r"Some Other CPU 9000.*not on this machine"):
        assert not foreign.check_machine(here)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch_table.check_machine(here)


def test_measure_with_parts_and_table(torch_table: LatencyTable) -> None:
    m = measure_spec(_small_spec(), "torch", warmup=0, min_runs=1, max_runs=2, max_seconds=0.01,
                     breakdown=True, table=torch_table)  # fmt: skip
    assert set(m.parts) == {"stem", *(f"layer {i}" for i in range(16)), "fusion attention",
                            "head"}  # fmt: skip
    # the measurement's figures are rounded to 4 decimals of a millisecond
    assert m.predicted["total"] == pytest.approx(
        torch_table.predict_ms(_small_spec().to_arch()), abs=5e-5
    )
    assert m.rows()[-1][0] == "total (end to end)"


def test_measure_repeats_back_to_back_and_states_their_agreement(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from archtools.cli.main import main
    from archtools.deploy.latency import repeatability

    m = measure_spec(_small_spec(), "torch", warmup=0, min_runs=2, max_runs=2, max_seconds=0.01,
                     repeat=3)  # fmt: skip
    assert len(m.repeats) == 3 and m.timing is m.repeats[0]
    assert all(t.count == 2 for t in m.repeats)
    spec = tmp_path / "spec.json"
    save_spec(_small_spec(), spec)
    with pytest.raises(SystemExit) as exc:
        main(["latency", "measure", str(spec), "--backend", "torch", "--runs", "2", "--min-runs",
              "1", "--warmup", "0", "--repeat", "4", "--format", "json"])  # fmt: skip
    assert exc.value.code == 0
    data = json.loads(capsys.readouterr().out)
    ms = data["repeats_ms"]
    assert len(ms) == 4 and ms[0] == data["latency"]["median_ms"]
    want = sum(abs(ms[i + 1] / ms[i] - 1) <= 0.10 for i in range(len(ms) - 1))
    r = data["repeatability"]
    assert r["consecutive"] == 3 and r["within"] == want
    assert r["spread"] == pytest.approx(max(ms) / min(ms) - 1)
    med = sorted(ms)[1:3]
    assert r["within_median"] == sum(abs(2 * v / sum(med) - 1) <= 0.10 for v in ms)
    assert repeatability([10.0, 11.0, 12.5])["within"] == 1  # 11/10 - 1 = 10 %: inside the band
    with pytest.raises(ArchtoolsError, match="at least 2"):
        repeatability([1.0])


class CpuEvent:
    """A CPU stand-in for ``torch.cuda.Event`` (the CPU has no timing events): numbered in the
    order made; ``elapsed_time`` is a figure no host clock gives (100 + the start's number), so
    a timing that reports it can only have come from the events."""

    made = 0
    waits = 0

    def __init__(self) -> None:
        CpuEvent.made += 1
        self.number = CpuEvent.made
        self.recorded = False

    def record(self) -> None:
        self.recorded = True

    def synchronize(self) -> None:
        assert self.recorded
        CpuEvent.waits += 1

    def elapsed_time(self, end: CpuEvent) -> float:
        assert self.recorded and end.recorded and end.number == self.number + 1
        return 100.0 + self.number


def test_cuda_clock_times_each_run_by_its_events_and_waits_for_it() -> None:
    from archtools.deploy.runtime import time_runs

    CpuEvent.made = CpuEvent.waits = 0
    calls: list[int] = []
    t = time_runs(lambda: calls.append(CpuEvent.made), warmup=2, min_runs=3, max_runs=3,
                  max_seconds=10.0, clock="cuda", event=CpuEvent)  # fmt: skip
    # 2 warm-ups each waited for (events 1, 2), then runs with events (3, 4), (5, 6), (7, 8)
    assert len(calls) == 5 and CpuEvent.made == 8 and CpuEvent.waits == 5
    assert calls[:2] == [0, 1] and calls[2:] == [4, 6, 8]  # a run's two events exist before it
    assert t.clock == "cuda" and t.count == 3
    assert (t.min_ms, t.median_ms) == (103.0, 105.0) and t.wall_median_ms < 100.0
    # on the wall clock the events still end every run (a GPU's runs are waited for)
    CpuEvent.made = CpuEvent.waits = 0
    w = time_runs(lambda: None, warmup=1, min_runs=2, max_runs=2, max_seconds=10.0,
                  clock="wall", event=CpuEvent)  # fmt: skip
    assert CpuEvent.waits == 3 and w.clock == "wall" and w.median_ms < 100.0


def test_measure_on_cuda_is_refused_without_one_and_runs_on_the_stand_in() -> None:
    if not torch.cuda.is_available():
        with pytest.raises(ArchtoolsError, match="CUDA is not available"):
            measure_spec(_small_spec(), "torch", device="cuda", clock="cuda")
    m = measure_spec(_small_spec(), "torch", warmup=0, min_runs=2, max_runs=2, max_seconds=0.01,
                     clock="cuda", event=CpuEvent, breakdown=True)  # fmt: skip
    assert m.timing.clock == "cuda" and m.timing.median_ms > 100.0
    assert m.overhead is not None and all(p.clock == "cuda" for p in m.parts.values())
    line = machine_line({**m.machine, "gpu": "NVIDIA H100"})
    assert line.endswith("| NVIDIA H100") and not m.machine_line.endswith("H100")


def test_table_refuses_another_resolution(torch_table: LatencyTable) -> None:
    with pytest.raises(ArchtoolsError, match="32x32"):
        torch_table.check_resolution(64, 64, 9)


def _bad_table(tmp_path: Path, torch_table: LatencyTable) -> Path:
    d = torch_table.as_dict()
    d["entries"].pop(next(iter(d["entries"])))
    path = tmp_path / "lut.json"
    path.write_text(json.dumps(d))
    return path


def test_cli_errors(tmp_path: Path, torch_table: LatencyTable,
                    capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    spec = tmp_path / "spec.json"
    save_spec(_small_spec(), spec)
    cases = [
        (["latency", "measure", str(spec), "--backend", "nope"], "--backend"),
        (["latency", "measure", str(spec), "--runs", "0"], "min runs"),
        (["latency", "measure", str(spec), "--repeat", "0"], "--repeat"),
        (["latency", "measure", str(spec), "--device", "tpu"], "--device"),
        (["latency", "measure", str(spec), "--device", "cuda", "--clock", "cpu"], "--clock"),
        (["latency", "measure", str(spec), "--clock", "cuda"], "--device cuda"),
        (["latency", "measure", str(spec), "--device", "cuda", "--backend", "onnxruntime"],
         "onnxruntime runs on the CPU"),
        (["latency", "measure", str(spec), "--table", str(_bad_table(tmp_path, torch_table))],
         "lut.json: $.entries"),
        (["latency", "table", "-o", str(tmp_path / "t.json"), "--threads", "0"], "--threads"),
        (["export", str(spec), "-o", str(tmp_path / "n.onnx"), "--opset", "12"], "--opset"),
        (["export", str(spec), "-o", str(tmp_path / "n.onnx"), "--exporter", "x"], "--exporter"),
    ]  # fmt: skip
    from archtools.cli.main import main

    for argv, what in cases:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("archtools: error:") and what in err and err.count("\n") == 1, err
        assert not (tmp_path / "t.json").exists() and not (tmp_path / "n.onnx").exists()


def test_cli_foreign_table_warning_line(tmp_path: Path, torch_table: LatencyTable,
                                        capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    spec = tmp_path / "spec.json"
    save_spec(_small_spec(), spec)
    foreign = replace(torch_table, machine={**torch_table.machine, "cpu": "Other CPU"})
    lut = tmp_path / "lut.json"
    foreign.save(str(lut))
    from archtools.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["latency", "measure", str(spec), "--backend", "torch", "--runs", "2", "--min-runs",
              "1", "--warmup", "0", "--table", str(lut), "--format", "json"])  # fmt: skip
    assert exc.value.code == 0
    out = capsys.readouterr()
    assert "warning:" in out.err and "Other CPU" in out.err
    assert machine_line(machine_info("torch", 1)) in out.err
    data = json.loads(out.out)
    assert data["table_machine_matches"] is False and "predicted_ms" in data


def test_cli_export_writes_checked_model(tmp_path: Path) -> None:
    spec = tmp_path / "spec.json"
    save_spec(_small_spec(), spec)
    out = tmp_path / "net.onnx"
    r = runner.invoke(app, ["export", str(spec), "-o", str(out), "--exporter", "torchscript",
                            "--format", "json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    data = json.loads(r.output)
    assert data["check"]["ok"] and data["metadata"]["archtools.compact_id"] in r.output
    assert read_metadata(out)["archtools.spec_name"] == "small"


def test_eval_on_onnxruntime_equals_torch(tmp_path: Path) -> None:
    from archtools.data.synthetic import write_descriptor
    from archtools.spec import spec_to_dict

    spec = ArchSpec.from_arch(Arch((1,) * 16, 0), name="tiny", height=64, width=64)
    spec_path = tmp_path / "spec.json"
    save_spec(spec, spec_path)
    torch.manual_seed(1)
    ckpt = tmp_path / "ckpt.pt"
    torch.save({"state_dict": Network(spec.to_arch(), 9).state_dict(),
                "spec": spec_to_dict(spec), "outputs": "heatmap"}, ckpt)  # fmt: skip
    write_descriptor(tmp_path / "syn", n=3, height=64, width=64)
    outs = {}
    for backend in ("torch", "onnxruntime"):
        r = runner.invoke(app, ["eval", str(spec_path), "--weights", str(ckpt), "--data",
                                str(tmp_path / "syn"), "--records", "--format", "json",
                                "--backend", backend, "--batch-size", "2"])  # fmt: skip
        assert r.exit_code == 0, r.output
        outs[backend] = json.loads(r.stdout)
    assert outs["onnxruntime"]["settings"]["backend"] == "onnxruntime"
    a, b = outs["torch"]["records"], outs["onnxruntime"]["records"]
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b, strict=True):
        # float32 rounding moves the sub-pixel peak by ~1e-3 px (of ~40)
        assert ra["keypoint_error_px"] == pytest.approx(rb["keypoint_error_px"], rel=1e-4)


def test_calibration_fits_a_factor_and_an_affine_map() -> None:
    from archtools.deploy.correlate import Correlation

    rng = np.random.default_rng(0)
    table = rng.uniform(1.0, 20.0, 40)
    res = Correlation(32, 32, 9, machine_info("onnxruntime", 1), Protocol())
    # measured = 3 ms + 1.5 x table: no one factor maps it within 10 % over 1-20 ms, the
    # affine fit does exactly
    res.rows = [{"kind": "uniform", "table_ms": float(t), "measured_ms": 3.0 + 1.5 * float(t)}
                for t in table]  # fmt: skip
    cal = res.calibration(n_fit=20)
    assert cal["held_out"] == 20
    aff = cal["affine"]
    assert aff["offset_ms"] == pytest.approx(3.0) and aff["slope"] == pytest.approx(1.5)
    assert aff["within_10pct"] == 20 and abs(aff["error_quantiles"][50]) < 1e-9
    ratio = 1.5 + 3.0 / table
    e = (cal["scale"] * table - (3.0 + 1.5 * table)) / (3.0 + 1.5 * table)
    assert cal["scale"] == pytest.approx(float(np.median(ratio[np.random.default_rng(0)
                                                         .permutation(40)[:20]])))  # fmt: skip
    assert cal["within_10pct"] < 20 and np.abs(e).max() > 0.1

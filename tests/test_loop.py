"""The shared training loop: AMP, resume onto another device, Slurm, SIGTERM, train's loop."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch
from warm import CLI, start_code

from archtools.cli.main import main
from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.search.checkpoint import last_checkpoint_path, load_checkpoint, rng_state
from archtools.search.config import build_search_config, build_train_config
from archtools.search.loop import Hooks
from archtools.search.runtime import TORCHRUN_LINE, Runtime, slurm_environment
from archtools.search.train import train_network
from archtools.search.trainer import Search, run_search
from archtools.space import CANDIDATE_NAMES, Arch
from archtools.spec import ArchSpec

TINY: dict[str, Any] = {
    "height": 32, "width": 32, "batch_size": 2, "train_size": 8, "val_size": 4,
    "num_threads": 1, "progress": False, "candidates": ["k3_e1_g3", "skip"], "fusions": ["simple"],
}  # fmt: skip


def _steps(path: Path) -> list[int]:
    return list(pd.read_csv(path).groupby("step").size().index)


def test_amp_modes_resolve_and_refuse() -> None:
    assert Runtime.create("cpu", "auto").amp == "off"  # auto: off on the CPU
    bf16 = Runtime.create("cpu", "bf16")
    assert bf16.amp_dtype == torch.bfloat16 and not bf16.grad_scaler().is_enabled()
    with pytest.raises(ArchtoolsError, match="fp16' needs CUDA"):
        Runtime.create("cpu", "fp16")
    with bf16.autocast():
        y = torch.nn.Linear(4, 4)(torch.ones(2, 4))
    assert y.dtype == torch.bfloat16


@pytest.mark.parametrize("impl", ["naive", "fused"])
def test_search_under_bf16_autocast_on_the_cpu(tmp_path: Path, impl: str) -> None:
    cfg = build_search_config({**TINY, "steps": 3, "amp": "bf16", "impl": impl})
    result = run_search(cfg, tmp_path / "run")
    assert result.summary["amp"] == "bf16" and result.summary["status"] == "complete"
    assert result.summary["impl"]["impl"] == impl  # what ran is recorded
    assert result.summary["objective"]["flops_unit"] == cfg.flops_unit
    assert result.summary["discretization"]["budget_gflops"] == result.summary["budget_gflops"]
    scalars = pd.read_csv(tmp_path / "run" / "scalars.csv")
    cols = ["loss_train", "loss_total", "grad_norm_weights", "grad_norm_arch"]
    assert scalars[cols].notna().all().all() and (scalars[cols].abs() < float("inf")).all().all()


def test_fp16_loss_scaling_path_of_both_steps(tmp_path: Path) -> None:
    # fp16 autocast with a live GradScaler (the CUDA default's path), run on the CPU: the
    # architecture step's autograd.grad gradients are scaled, unscaled and clipped
    rt = Runtime(torch.device("cpu"), "fp16")
    cfg = build_search_config({**TINY, "steps": 3, "impl": "naive"})
    search = Search(cfg, tmp_path / "run", runtime=rt)
    assert search.scaler_a.is_enabled() and search.scaler_w.is_enabled()
    result = search.run()
    assert result.summary["status"] == "complete"
    # overflowing scales (2**16 first) skip their step and back off; a step with finite
    # gradients updates the alphas, which stay finite
    assert search.scaler_a.get_scale() < 2.0**16
    norms = pd.read_csv(tmp_path / "run" / "scalars.csv")["grad_norm_arch"]
    assert norms.notna().any()
    alpha = search.supernet.alpha.detach()
    assert bool(torch.isfinite(alpha).all()) and bool((alpha != cfg.alpha_init).any())


@pytest.mark.filterwarnings("ignore:.*meta parameter")
def test_resume_onto_another_device_places_every_part(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = build_search_config({**TINY, "steps": 4, "checkpoint_every": 2, "impl": "naive",
                               "prune": False, "keep_checkpoint": "last"})  # fmt: skip
    run_search(cfg.model_copy(update={"steps": 2}), run)
    ck = load_checkpoint(last_checkpoint_path(run))
    torch.manual_seed(123)  # anything but the checkpoint's state
    # the meta device stands in for a GPU: the loop loads to the CPU and moves each part
    meta = Search(cfg, run, resume=True, runtime=Runtime(torch.device("meta"), "off"))
    assert meta.supernet.alpha.device.type == "meta" and meta.step == 2
    assert torch.equal(torch.get_rng_state(), ck["rng"]["torch"])  # a CPU state, restored
    for opt in (meta.opt_w, meta.opt_a):
        for state in opt.state.values():
            assert state["exp_avg"].device.type == "meta"  # on the parameters' device
            assert state["step"].device.type == "cpu"  # AdamW keeps its step count on the CPU
    meta.lock.release()
    result = run_search(cfg, run, resume=True)  # and the run goes on on the CPU
    assert result.summary["status"] == "complete" and result.summary["resumed_from"] == [2]
    assert _steps(run / "scalars.csv") == [1, 2, 3, 4]


def test_cuda_rng_states_are_kept_per_rank() -> None:
    states = [torch.full((16,), r, dtype=torch.uint8) for r in range(3)]  # one per rank
    saved = rng_state(states)
    assert [int(t[0]) for t in saved["cuda"]] == [0, 1, 2]
    assert all(t.device.type == "cpu" for t in saved["cuda"])


def test_slurm_variables_are_mapped_or_refused() -> None:
    env = {"SLURM_PROCID": "3", "SLURM_NTASKS": "8", "SLURM_LOCALID": "1",
           "SLURM_JOB_NODELIST": "gpu-[07-08]", "SLURM_JOB_ID": "4242"}  # fmt: skip
    mapped = slurm_environment(env)
    port = str(10000 + 4242 % 20000)  # derived from the job id
    assert mapped == {"RANK": "3", "WORLD_SIZE": "8", "LOCAL_RANK": "1",
                      "MASTER_ADDR": "gpu-07", "MASTER_PORT": port}  # fmt: skip
    given = slurm_environment({**env, "MASTER_ADDR": "10.0.0.1", "MASTER_PORT": "29500"})
    assert (given["MASTER_ADDR"], given["MASTER_PORT"]) == ("10.0.0.1", "29500")
    assert slurm_environment({**env, "RANK": "0"}) == {}  # torchrun already set it up
    assert slurm_environment({**env, "SLURM_NTASKS": "1"}) == {}
    with pytest.raises(ArchtoolsError) as info:
        slurm_environment({"SLURM_PROCID": "0", "SLURM_NTASKS": "2", "SLURM_LOCALID": "0"})
    assert TORCHRUN_LINE in str(info.value) and "MASTER_ADDR" in str(info.value)


def test_sigterm_checkpoints_and_resume_continues(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = {**TINY, "steps": 40, "checkpoint_every": 100, "log_every": 1}
    sets = [x for k, v in cfg.items() for x in ("--set", f"{k}={json.dumps(v)}")]
    # `archtools search` in a real process (a warm fork: tests/warm.py)
    proc = start_code(CLI, "search", "--out", str(run), *sets, env={"OMP_NUM_THREADS": "1"})
    scalars = run / "scalars.csv"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if scalars.is_file() and len(scalars.read_text().splitlines()) > 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the search ended before SIGTERM"
    os.kill(proc.pid, signal.SIGTERM)
    err = proc.result(timeout=120).stderr
    assert proc.returncode == 1 and "stopped by SIGTERM" in err, err
    stopped = json.loads((run / "run.json").read_text())
    at = load_checkpoint(last_checkpoint_path(run))["step"]
    assert stopped["status"] == "stopped" and stopped["steps_done"] == at and 3 <= at < 40
    assert _steps(scalars) == list(range(1, at + 1))
    with pytest.raises(SystemExit) as info:
        main(["search", "--out", str(run), "--resume", "--format", "json"])
    assert info.value.code == 0
    assert _steps(scalars) == list(range(1, 41))
    assert json.loads((run / "run.json").read_text())["resumed_from"] == [at]


def test_training_shares_the_loop_hooks_and_nan_stop(tmp_path: Path) -> None:
    arch = Arch(tuple([1 << CANDIDATE_NAMES.index("k3_e1_g3")] * 16), 0)
    spec = ArchSpec.from_arch(arch, name="tiny", height=32, width=32, keypoints=9)
    cfg = build_train_config({"height": 32, "width": 32, "batch_size": 2, "train_size": 8,
                              "val_size": 4, "num_threads": 1, "progress": False,
                              "checkpoint_every": 2, "steps": 5})  # fmt: skip

    def nan_at_4(s: int, phase: str, x: torch.Tensor) -> torch.Tensor:
        return x * float("nan") if (s, phase) == (4, "train") else x

    out = tmp_path / "train"
    with pytest.raises(ArchtoolsFailure, match=r"non-finite loss \(nan\) at step 4.*last good"):
        train_network(spec, cfg, out, hooks=Hooks(on_batch=nan_at_4))
    assert load_checkpoint(last_checkpoint_path(out))["step"] == 2
    assert _steps(out / "scalars.csv") == [1, 2, 3]
    result = train_network(spec, cfg, out, resume=True)
    assert result.summary["status"] == "complete" and _steps(out / "scalars.csv") == [1, 2, 3, 4, 5]
    again = train_network(spec, cfg, out, resume=True)
    assert again.note is not None and "already complete" in again.note


def test_the_architecture_step_computes_only_the_alphas_gradients(tmp_path: Path) -> None:
    search = Search(build_search_config({**TINY, "steps": 1}), tmp_path / "run")
    search.lock.release()
    search._arch_step(1, 0.5)
    assert all(p.grad is None for p in search.supernet.weight_parameters())
    assert all(p.grad is not None for p in search.supernet.arch_parameters())


def test_trace_rows_are_copied_once_per_log_interval(tmp_path: Path) -> None:
    run = tmp_path / "run"
    seen: dict[int, int] = {}

    def rows(s: int) -> None:
        path = run / "scalars.csv"
        seen[s] = len(path.read_text().splitlines()) - 1 if path.is_file() else 0

    cfg = build_search_config({**TINY, "steps": 7, "log_every": 3, "checkpoint_every": 100})
    run_search(cfg, run, hooks=Hooks(after_step=rows))
    # the trace reaches the disk at steps 3 and 6 (log_every) and 7 (the end) only
    assert seen == {1: 0, 2: 0, 3: 3, 4: 3, 5: 3, 6: 6, 7: 7}


def test_cuda_settings_are_left_alone_off_cuda() -> None:
    from archtools.search.loop import apply_cuda_settings

    before = (torch.backends.cudnn.benchmark, torch.get_float32_matmul_precision())
    cfg = build_search_config({"cudnn_benchmark": not before[0], "matmul_precision": "medium"})
    apply_cuda_settings(cfg, torch.device("cpu"))
    assert (torch.backends.cudnn.benchmark, torch.get_float32_matmul_precision()) == before


@pytest.mark.parametrize("amp", ["off", "bf16"])
def test_auto_impl_of_a_short_run_without_a_verdict_is_naive(
    tmp_path: Path, amp: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a run too short to time both implementations (archtools.search.implprobe; the probe
    # itself: tests/test_implprobe.py) and no cached verdict for its shape: naive
    monkeypatch.setenv("ARCHTOOLS_CACHE_DIR", str(tmp_path / "cache"))
    cfg = build_search_config({**TINY, "steps": 1, "amp": amp})
    search = Search(cfg, tmp_path / "run")
    try:
        assert (search.impl.impl, search.impl.requested, search.impl.probe) == (
            "naive", "auto", None)  # fmt: skip
        assert search.supernet.impl == "naive" and "too short" in search.impl.reason
    finally:
        search.lock.release()

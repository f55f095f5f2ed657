"""The thin supernet trainer: alternating first-order bilevel search (paper section 3, SPEC 9).

Each global step ``s``:

1. **weights**: a train batch, the task loss, AdamW on the network's weights (lr 1e-3);
2. **architecture**: a validation batch, ``task loss + lambda * ReLU(FLOPs_total - budget)``
   with FLOPs_total the analytic expected FLOPs under the live gate weights and the fusion's
   Gumbel-softmax sample, AdamW on the alphas (cosine lr 1e-2 -> 1e-4).

Both with gradient clipping at norm 1.0 and, on CUDA, AMP with dynamic loss scaling. After
the architecture update, with ``prune`` on (the default), a
:class:`~archtools.search.prune.CandidatePruner` counts the candidates whose weight is below
``prune_threshold``; one closed for ``prune_patience`` consecutive steps is pruned for good: its
weight is 0 from then on (in the layer's sum, the expected-FLOPs term and the trace's ``weight``
column, which SPEC section 8 defines as what the layer multiplies the output by; its ``alpha``
is still logged), and the fast layers stop running it. The pruner's state is checkpointed. The
schedules (eps, lambda, lr, tau) are functions of the step; batches come from a stateless
seeded order; so a run is reproducible from its seed on a CPU and a resumed run continues as if
never stopped. Under ``torchrun`` the supernet is wrapped in DistributedDataParallel (gradients
of weights and alphas averaged over the ranks), every ``sync_check_every`` steps and at every
checkpoint the alphas are compared across ranks (a difference stops the run), and rank 0 alone
writes the run directory.

Run directory: ``config.yaml`` (resolved), ``gates.csv`` and ``scalars.csv``
(:mod:`archtools.search.trace`), ``checkpoints/last.pt`` (atomic), ``final_spec.json`` and
``run.json`` (a summary: status, steps, timing, budget, final FLOPs, world size).

A NaN or infinite loss stops the run with an :class:`~archtools.errors.ArchtoolsFailure`
naming the step; ``checkpoints/last.pt`` is left as it was (the last good one).

Example:
    >>> from archtools.search.config import build_search_config
    >>> at = schedules_of(build_search_config({"steps": 11}).resolved()).at
    >>> [round(at(s, 11)["lambda"], 2) for s in (1, 6, 11)], round(at(11, 11)["eps"], 6)
    ([0.1, 0.55, 1.0], 0.001)
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.flops import GFLOP, arch_cost, space_costs
from archtools.io import atomic_write_text
from archtools.nn.fused.layer import FastMixedLayer
from archtools.search.prune import CandidatePruner
from archtools.nn.supernet import Supernet
from archtools.search.checkpoint import (
    SEARCH_FORMAT,
    last_checkpoint_path,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from archtools.search.config import CONFIG_NAME, SearchConfig, save_config
from archtools.search.data import BatchOrder, config_splits
from archtools.search.discretize import supernet_spec
from archtools.search.objective import FlopsTerm, flops_penalty, heatmap_loss
from archtools.search.runtime import Runtime
from archtools.search.schedules import Schedule, SearchSchedules
from archtools.search.trace import GATES_NAME, SCALARS_NAME, TraceWriter, truncate_csv
from archtools.spec import ArchSpec, save_spec, spec_to_dict

FINAL_SPEC_NAME = "final_spec.json"
RUN_NAME = "run.json"
RUN_FORMAT = "archtools.run/1"
RUN_FILES = (CONFIG_NAME, GATES_NAME, SCALARS_NAME, FINAL_SPEC_NAME, RUN_NAME)


@dataclass
class SearchResult:
    """What a finished search returns.

    Attributes:
        run_dir: the run directory.
        spec: the discretised architecture (also in ``final_spec.json``).
        summary: the ``run.json`` contents.
    """

    run_dir: Path
    spec: ArchSpec
    summary: dict[str, Any]


def schedules_of(cfg: SearchConfig) -> SearchSchedules:
    """The four schedules of a resolved config."""
    assert cfg.eps_start is not None and cfg.eps_end is not None, "resolve the config first"
    return SearchSchedules(
        eps=Schedule(cfg.eps_start, cfg.eps_end, cfg.eps_schedule),
        lam=Schedule(cfg.lambda_start, cfg.lambda_end, cfg.lambda_schedule),
        lr_arch=Schedule(cfg.lr_arch_start, cfg.lr_arch_end, cfg.lr_arch_schedule),
        tau=Schedule(cfg.tau_start, cfg.tau_end, cfg.tau_schedule),
    )


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and Python's generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def check_run_dir(run_dir: Path, resume: bool) -> None:
    """Refuse to start over an existing run, or to resume a directory without a checkpoint.

    Raises:
        ArchtoolsError: naming the directory and what to do.
    """
    if resume:
        if not last_checkpoint_path(run_dir).is_file():
            raise ArchtoolsError("nothing to resume: no checkpoints/last.pt", where=str(run_dir))
        return
    found = [n for n in (*RUN_FILES, "checkpoints") if (run_dir / n).exists()]
    if found:
        raise ArchtoolsError(
            f"already holds a run ({', '.join(found)}): pass --resume, or another --out",
            where=str(run_dir),
        )


def _finite(x: Tensor) -> bool:
    return bool(torch.isfinite(x.detach()).all())


class Search:
    """One search run (see the module docstring); :meth:`run` does the work.

    Args:
        config: the search config (resolved here).
        run_dir: the run directory.
        resume: continue from ``checkpoints/last.pt``.
        runtime: device and processes (default: :meth:`Runtime.create` from the config).
    """

    def __init__(
        self,
        config: SearchConfig,
        run_dir: str | Path,
        resume: bool = False,
        runtime: Runtime | None = None,
    ) -> None:
        self.cfg = cfg = config.resolved()
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.t0 = time.perf_counter()
        self.rt = runtime or Runtime.create(cfg.device, cfg.amp)
        assert cfg.budget_gflops is not None
        self.budget = float(cfg.budget_gflops)
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        check_run_dir(self.run_dir, resume)
        self.rt.barrier()  # every rank has looked before rank 0 writes
        seed_everything(cfg.seed)
        self.train, self.val = config_splits(cfg)
        rt = self.rt
        self.train_order = BatchOrder(len(self.train), cfg.batch_size, cfg.seed, rt.rank, rt.world)
        self.val_order = BatchOrder(len(self.val), cfg.batch_size, cfg.seed + 1, rt.rank, rt.world)
        self.total = cfg.resolved_steps(self.train_order.steps_per_epoch)
        self.schedules = schedules_of(cfg)
        self.supernet = Supernet(
            cfg.keypoints,
            cfg.space(),
            gate=cfg.gate,
            alpha_init=cfg.alpha_init,
            impl=cfg.impl,
            activations=cfg.activations,
        ).to(rt.device)
        if cfg.compile:  # each fast layer compiled on its own (recompiled when pruned)
            for layer in self.supernet.net.layers:
                if isinstance(layer, FastMixedLayer):
                    layer.compile()
        self.model: nn.Module = self.supernet
        self.pruner: CandidatePruner | None = None
        if cfg.prune:
            self.pruner = CandidatePruner(
                self.supernet.mask.cpu(), cfg.prune_threshold, cfg.prune_patience
            )
        if rt.world > 1:
            ids = [rt.device.index] if rt.device.type == "cuda" else None
            # pruned fast blocks leave parameters unused (the same ones on every rank: the
            # alphas are kept equal); DDP must then look for them in each backward pass
            unused = self.pruner is not None and cfg.impl == "fast"
            self.model = nn.parallel.DistributedDataParallel(
                self.supernet, device_ids=ids, find_unused_parameters=unused
            )
        costs = space_costs(cfg.height, cfg.width, cfg.keypoints, cfg.convention)
        self.flops = FlopsTerm(costs)
        sn = self.supernet
        self.opt_w = torch.optim.AdamW(
            list(sn.weight_parameters()), lr=cfg.lr_weights, weight_decay=cfg.weight_decay
        )
        self.opt_a = torch.optim.AdamW(
            sn.arch_parameters(), lr=cfg.lr_arch_start, weight_decay=cfg.arch_weight_decay
        )
        self.scaler_w, self.scaler_a = rt.grad_scaler(), rt.grad_scaler()
        self.step = 0
        self.wall_before = 0.0
        self.sync_checks = 0
        self.resumed_from: list[int] = []
        if resume:
            self._load()
        self.writer: TraceWriter | None = None
        if rt.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, self.run_dir / CONFIG_NAME)
            if resume:
                for name in (GATES_NAME, SCALARS_NAME):
                    truncate_csv(self.run_dir / name, self.step)
            self.writer = TraceWriter(
                self.run_dir, sn.mask.cpu().numpy(), sn.fusion_mask.cpu().numpy()
            )
        self.rt.barrier()

    # -- checkpoints -------------------------------------------------------------------------
    def _state(self, epoch: int) -> dict[str, Any]:
        sn = self.supernet
        return {
            "format": SEARCH_FORMAT,
            "state_dict": sn.state_dict(),
            "arch": {
                "alpha": sn.alpha.detach().cpu(),
                "fusion_alpha": sn.fusion_alpha.detach().cpu(),
            },
            "optimizers": {"weights": self.opt_w.state_dict(), "arch": self.opt_a.state_dict()},
            "scalers": {"weights": self.scaler_w.state_dict(), "arch": self.scaler_a.state_dict()},
            "step": self.step,
            "epoch": epoch,
            "wall_s": self.wall_before + time.perf_counter() - self.t0,
            "resumed_from": list(self.resumed_from),
            "rng": rng_state(),
            "pruner": None if self.pruner is None else self.pruner.state_dict(),
            "config": self.cfg.to_dict(),
            "spec": spec_to_dict(self.spec()),
        }

    def _load(self) -> None:
        ck = load_checkpoint(last_checkpoint_path(self.run_dir), map_location=self.rt.device)
        if ck.get("format") != SEARCH_FORMAT:
            raise ArchtoolsError(
                "not a search checkpoint", where=str(last_checkpoint_path(self.run_dir))
            )
        self.supernet.load_state_dict(ck["state_dict"])
        self.opt_w.load_state_dict(ck["optimizers"]["weights"])
        self.opt_a.load_state_dict(ck["optimizers"]["arch"])
        self.scaler_w.load_state_dict(ck["scalers"]["weights"])
        self.scaler_a.load_state_dict(ck["scalers"]["arch"])
        if self.pruner is not None and ck.get("pruner") is not None:
            self.pruner.load_state_dict(ck["pruner"])
            self.supernet.set_live(self.pruner.live)
        self.step = int(ck["step"])
        self.wall_before = float(ck.get("wall_s", 0.0))
        self.resumed_from = [*ck.get("resumed_from", []), self.step]
        set_rng_state({**ck["rng"], "torch": ck["rng"]["torch"].cpu()})

    def _checkpoint(self, epoch: int) -> None:
        self._sync_check()
        if self.rt.is_main:
            assert self.writer is not None
            self.writer.sync()  # the trace reaches this step before the checkpoint says so
            save_checkpoint(self._state(epoch), last_checkpoint_path(self.run_dir))

    def _sync_check(self) -> None:
        self.rt.check_same(self.supernet.arch_parameters(), "architecture parameters")
        self.sync_checks += 1

    # -- one step ----------------------------------------------------------------------------
    def _stop_if_bad(self, loss: Tensor, what: str) -> None:
        if self.rt.any_rank(not _finite(loss)):
            ck = last_checkpoint_path(self.run_dir)
            kept = (
                f"the last good checkpoint is {ck}"
                if ck.is_file()
                else "no checkpoint was written yet"
            )
            message = (
                f"non-finite loss ({float(loss.detach()):.4g}) in the {what} at step "
                f"{self.step + 1}: the run stopped; {kept}"
            )
            self._write_summary("failed", failure=message)
            raise ArchtoolsFailure(message)

    def _weights_step(self, s: int) -> tuple[float, float]:
        cfg = self.cfg
        x, y, vis = self.train.batch(self.train_order.indices(s), self.rt.device)
        if cfg.fault_nan_at_step == s:
            x = x * float("nan")
        self.opt_w.zero_grad(set_to_none=True)
        self.opt_a.zero_grad(set_to_none=True)
        with self.rt.autocast():
            out = self.model(x)
        loss = heatmap_loss(out, y, vis, cfg.task_loss)
        self._stop_if_bad(loss, "weights step")
        self.scaler_w.scale(loss).backward()
        self.scaler_w.unscale_(self.opt_w)
        norm = nn.utils.clip_grad_norm_(list(self.supernet.weight_parameters()), cfg.grad_clip)
        self.scaler_w.step(self.opt_w)
        self.scaler_w.update()
        return float(loss.detach()), float(norm)

    def _arch_step(self, s: int, lam: float) -> dict[str, Any]:
        cfg, sn = self.cfg, self.supernet
        x, y, vis = self.val.batch(self.val_order.indices(s), self.rt.device)
        self.opt_w.zero_grad(set_to_none=True)
        self.opt_a.zero_grad(set_to_none=True)
        before = {
            "alpha": sn.alpha.detach().float().cpu().numpy().copy(),
            "fusion_alpha": sn.fusion_alpha.detach().float().cpu().numpy().copy(),
        }
        p = sn.fusion_weights(sample=True)
        with self.rt.autocast():
            out = self.model(x, fusion_weights=p)
        task = heatmap_loss(out, y, vis, cfg.task_loss)
        w = sn.candidate_weights()
        flops = self.flops(w, p)
        hinge = flops_penalty(flops, self.budget, lam, cfg.flops_unit)
        loss = task + hinge
        self._stop_if_bad(loss, "architecture step")
        with torch.no_grad():
            probs = sn.fusion_probs()
            mean = float(self.flops(w, probs))
        self.scaler_a.scale(loss).backward()
        self.scaler_a.unscale_(self.opt_a)
        norm = nn.utils.clip_grad_norm_(sn.arch_parameters(), cfg.grad_clip)
        self.scaler_a.step(self.opt_a)
        self.scaler_a.update()
        self._prune()
        return {
            **before,
            "weights": w.detach().float().cpu().numpy(),
            "fusion_probs": probs.detach().float().cpu().numpy(),
            "loss_task": float(task.detach()),
            "loss_flops": float(hinge.detach()),
            "loss_total": float(loss.detach()),
            "flops_expected": float(flops.detach()),
            "flops_mean": mean,
            "grad_norm_arch": float(norm),
        }

    def _prune(self) -> None:
        """Count closed gates on the updated alphas; prune those closed for long enough."""
        if self.pruner is None:
            return
        with torch.no_grad():
            w = self.supernet.candidate_weights()
        if self.pruner.update(w):
            self.supernet.set_live(self.pruner.live)

    def train_step(self, s: int) -> dict[str, Any]:
        """Search step ``s`` (1-based): a weights step, an architecture step, the trace rows.

        Returns:
            The step's scalar row (``scalars.csv`` columns but step, epoch and eps).
        """
        sched = self.schedules.at(s, self.total)
        sn = self.supernet
        sn.eps, sn.tau = sched["eps"], sched["tau"]
        for group in self.opt_a.param_groups:
            group["lr"] = sched["lr_arch"]
        self.model.train()
        loss_train, norm_w = self._weights_step(s)
        arch = self._arch_step(s, sched["lambda"])
        self.step = s
        active = sum(len(lay) for lay in self.spec().layers)
        scalars = {
            "loss_task": arch["loss_task"],
            "loss_flops": arch["loss_flops"],
            "lambda": sched["lambda"],
            "flops_expected": arch["flops_expected"],
            "lr_weights": self.opt_w.param_groups[0]["lr"],
            "lr_arch": sched["lr_arch"],
            "loss_train": loss_train,
            "loss_total": arch["loss_total"],
            "flops_mean": arch["flops_mean"],
            "tau": sched["tau"],
            "active": active,
            "grad_norm_weights": norm_w,
            "grad_norm_arch": arch["grad_norm_arch"],
        }
        if self.writer is not None:
            self.writer.write_step(
                s,
                self.train_order.epoch_of(s),
                alpha=arch["alpha"],
                weights=arch["weights"],
                fusion_alpha=arch["fusion_alpha"],
                fusion_probs=arch["fusion_probs"],
                eps=sn.gate.logged_eps(sched["eps"]),
                scalars=scalars,
            )
        return scalars

    # -- the run -----------------------------------------------------------------------------
    def spec(self) -> ArchSpec:
        """The current discretisation as a spec (provenance in ``meta``)."""
        cfg = self.cfg
        meta = {
            "source": "archtools search",
            "run": self.run_dir.name,
            "step": self.step,
            "budget_gflops": self.budget,
            "seed": cfg.seed,
            "gate_config": cfg.gate,
        }
        return supernet_spec(
            self.supernet,
            height=cfg.height,
            width=cfg.width,
            threshold=cfg.threshold,
            name=f"search-{self.run_dir.name}",
            meta=meta,
        )

    def final_flops(self) -> float:
        """Expected GFLOPs of the current alphas (fusion at its probabilities)."""
        sn = self.supernet
        with torch.no_grad():
            return float(self.flops(sn.candidate_weights(), sn.fusion_probs()))

    def _write_summary(self, status: str, failure: str | None = None) -> dict[str, Any]:
        cfg = self.cfg
        wall = self.wall_before + time.perf_counter() - self.t0
        spec = self.spec()
        done_here = self.step - (self.resumed_from[-1] if self.resumed_from else 0)
        here = time.perf_counter() - self.t0
        summary = {
            "format": RUN_FORMAT,
            "kind": "search",
            "status": status,
            "gate": cfg.gate,
            "budget_gflops": self.budget,
            "input": {"height": cfg.height, "width": cfg.width},
            "keypoints": cfg.keypoints,
            "steps_done": self.step,
            "steps_total": self.total,
            "steps_per_epoch": self.train_order.steps_per_epoch,
            "world_size": self.rt.world,
            "device": str(self.rt.device),
            "amp": self.rt.amp,
            "wall_s": round(wall, 3),
            "steps_per_s": round(done_here / here, 4) if here > 0 and done_here > 0 else None,
            "supernet_gflops": round(
                float(self.flops(self.supernet.mask.float(), self.supernet.fusion_mask.float())), 6
            ),
            "final": {
                "flops_expected_gflops": round(self.final_flops(), 6),
                "spec_gflops": round(
                    arch_cost(
                        spec.to_arch(), cfg.height, cfg.width, cfg.keypoints, cfg.convention
                    ).total_flops
                    / GFLOP,
                    6,
                ),
                "active_candidates": sum(len(lay) for lay in spec.layers),
                "compact_id": spec.compact_id(),
            },
            "alpha_sync": {"checks": self.sync_checks, "max_abs_diff": 0.0},
            "resumed_from": self.resumed_from,
            "failure": failure,
        }
        if self.rt.is_main:
            atomic_write_text(self.run_dir / RUN_NAME, json.dumps(summary, indent=2) + "\n")
        return summary

    def run(self) -> SearchResult:
        """Train to ``total`` steps, checkpointing; write the final spec and ``run.json``."""
        self.t0 = time.perf_counter()
        cfg = self.cfg
        self._write_summary("running")
        bar = tqdm(
            total=self.total,
            initial=self.step,
            disable=not (self.rt.is_main and cfg.progress),
            desc=f"search {cfg.gate}",
            dynamic_ncols=True,
            mininterval=0.5,
        )
        try:
            for s in range(self.step + 1, self.total + 1):
                row = self.train_step(s)
                bar.update(1)
                bar.set_postfix(
                    loss=f"{row['loss_total']:.4f}",
                    gflops=f"{row['flops_mean']:.4f}",
                    active=row["active"],
                    refresh=False,
                )
                if s % cfg.sync_check_every == 0 and s % cfg.checkpoint_every != 0:
                    self._sync_check()
                if s % cfg.checkpoint_every == 0 or s == self.total:
                    self._checkpoint(self.train_order.epoch_of(s))
        finally:
            bar.close()
            if self.writer is not None:
                self.writer.close()
        spec = self.spec()
        if self.rt.is_main:
            save_spec(spec, self.run_dir / FINAL_SPEC_NAME)
        summary = self._write_summary("complete")
        self.rt.barrier()
        return SearchResult(self.run_dir, spec, summary)


def run_search(config: SearchConfig, run_dir: str | Path, *, resume: bool = False) -> SearchResult:
    """Run (or resume) a search into ``run_dir`` and return its result.

    Under ``torchrun`` every process calls this; rank 0 writes the directory.

    Raises:
        ArchtoolsError: a bad config, or a run directory that cannot be used.
        ArchtoolsFailure: a non-finite loss, or alphas out of sync across ranks.
    """
    rt = Runtime.create(config.device, config.amp)
    try:
        return Search(config, run_dir, resume=resume, runtime=rt).run()
    finally:
        rt.close()

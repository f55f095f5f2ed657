"""The thin supernet trainer: alternating first-order bilevel search (paper section 3, SPEC 9).

Each global step ``s``:

1. **weights**: a train batch, the task loss, AdamW on the network's weights (lr 1e-3);
2. **architecture**: a validation batch, ``task loss + lambda * ReLU(FLOPs_total - budget)``
   with FLOPs_total the analytic expected FLOPs under the live gate weights and the fusion's
   Gumbel-softmax sample, AdamW on the alphas (cosine lr, DEFAULT_LR_ARCH). Only the alphas'
   gradients are computed (``torch.autograd.grad``); under DDP only they are averaged.

Both with gradient clipping at norm 1.0 and the config's AMP. After the architecture update,
with ``prune`` on (the default), a :class:`~archtools.search.prune.CandidatePruner` counts the
candidates whose weight is below ``prune_threshold``; one closed for ``prune_patience``
consecutive steps is pruned for good: its weight is 0 from then on (in the layer's sum, the
expected-FLOPs term and the trace's ``weight`` column, which SPEC section 8 defines as what the
layer multiplies the output by; its ``alpha`` is still logged), and the fast layers stop running
it from the next flush of the trace (the pruner works on the device, copying nothing to the host
within a step). The pruner's state is checkpointed. The schedules (eps, lambda, lr, tau) are
functions of the step; batches come from a stateless seeded order; so a run is reproducible
from its seed on a CPU and a resumed run continues as if never stopped. Under ``torchrun`` the
supernet is wrapped in DistributedDataParallel for the weights step, every ``sync_check_every``
steps and at every checkpoint the alphas are compared across ranks (a difference stops the
run), and rank 0 alone writes the run directory.

The trace values of a step stay on the device; every ``log_every`` steps they are copied off
it at once and written (:mod:`archtools.search.trace`). The spec is not rebuilt every step:
the ``active`` column counts, on the device, the candidates the threshold rule of
:mod:`archtools.search.discretize` keeps (an empty layer counting its largest; one per layer
for softmax gates), before any fit to the budget; the (fitted) spec is built at checkpoints
and at the end. Run directory: ``config.yaml``
(resolved), ``gates.csv`` and ``scalars.csv``, ``checkpoints/last.pt`` (atomic),
``final_spec.json`` with the inputs it was decided from beside it (``final_selection.json``:
the weights after the last architecture update, at full precision; read by ``archtools
discretize RUN``, :mod:`archtools.analysis.final`) and ``run.json`` (a summary: status, steps,
timing, budget, final FLOPs, world size, ``objective`` and ``discretization``:
:func:`archtools.search.discretize.run_fields`, and ``impl``: the implementation
:func:`archtools.search.implprobe.decide_impl` chose, with its reason and, for ``auto``,
the timed steps of both implementations and whether they came from the cache). Set-up, AMP,
the non-finite stop, checkpoints, resume and SIGTERM are the shared loop's
(:mod:`archtools.search.loop`).

Example:
    >>> from archtools.search.config import build_search_config
    >>> cfg = build_search_config({"steps": 11, "lambda_start": 0.1, "lambda_end": 1.0})
    >>> at = schedules_of(cfg.resolved()).at
    >>> [round(at(s, 11)["lambda"], 2) for s in (1, 6, 11)], round(at(11, 11)["eps"], 6)
    ([0.1, 0.55, 1.0], 0.001)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from archtools.flops import GFLOP, arch_cost, space_costs
from archtools.nn.fused.layer import FastMixedLayer
from archtools.nn.fused.ops import allocator_settings
from archtools.nn.supernet import Supernet
from archtools.search.checkpoint import SEARCH_FORMAT
from archtools.search.config import CONFIG_NAME, SearchConfig, save_config
from archtools.search.data import BatchOrder, batch_order, config_splits, data_summary
from archtools.search.discretize import Discretization, run_fields, supernet_discretization
from archtools.search.implprobe import decide_impl
from archtools.search.latency import LatencyBudget
from archtools.search.loop import Hooks, RunLoop, seed_everything
from archtools.search.memory import plan_for_run, recompute_layers
from archtools.search.objective import FlopsTerm, flops_penalty, heatmap_loss
from archtools.search.prune import CandidatePruner
from archtools.search.rundir import FINAL_SPEC_NAME, RUN_FILES, RUN_FORMAT, RUN_NAME
from archtools.search.runtime import Runtime
from archtools.search.schedules import Schedule, SearchSchedules
from archtools.search.trace import GATES_NAME, SCALARS_NAME, TraceWriter, truncate_csv
from archtools.spec import ArchSpec, load_spec, save_spec, spec_to_dict

__all__ = [
    "FINAL_SPEC_NAME",
    "RUN_FILES",
    "RUN_FORMAT",
    "RUN_NAME",
    "Search",
    "SearchResult",
    "run_search",
    "schedules_of",
    "seed_everything",
]

# the device values of a step, in the order they are packed for the one copy off the device
_ARRAYS = ("alpha", "weights", "fusion_alpha", "fusion_probs")
_VALUES = ("loss_task", "loss_flops", "flops_expected", "loss_train", "loss_total")
_VALUES2 = ("flops_mean", "active", "grad_norm_weights", "grad_norm_arch")


@dataclass
class SearchResult:
    """What a finished search returns.

    Attributes:
        run_dir: the run directory.
        spec: the discretised architecture (also in ``final_spec.json``).
        summary: the ``run.json`` contents.
        note: a remark for the user (e.g. that a resumed run was already complete).
    """

    run_dir: Path
    spec: ArchSpec
    summary: dict[str, Any]
    note: str | None = None


def schedules_of(cfg: SearchConfig) -> SearchSchedules:
    """The four schedules of a resolved config."""
    assert cfg.eps_start is not None and cfg.eps_end is not None, "resolve the config first"
    return SearchSchedules(
        eps=Schedule(cfg.eps_start, cfg.eps_end, cfg.eps_schedule),
        lam=Schedule(cfg.lambda_start, cfg.lambda_end, cfg.lambda_schedule),
        lr_arch=Schedule(cfg.lr_arch_start, cfg.lr_arch_end, cfg.lr_arch_schedule),
        tau=Schedule(cfg.tau_start, cfg.tau_end, cfg.tau_schedule),
    )


class Search(RunLoop):
    """One search run (see the module docstring); :meth:`run` does the work.

    Args:
        config: the search config (resolved here).
        run_dir: the run directory.
        resume: continue from ``checkpoints/last.pt``.
        runtime: device and processes (default: :meth:`Runtime.create` from the config).
        restart: discard a previous run in ``run_dir`` and start over.
        hooks: test-only callbacks (:class:`~archtools.search.loop.Hooks`).
    """

    kind = "search"
    checkpoint_format = SEARCH_FORMAT

    def __init__(
        self,
        config: SearchConfig,
        run_dir: str | Path,
        resume: bool = False,
        runtime: Runtime | None = None,
        *,
        restart: bool = False,
        hooks: Hooks | None = None,
    ) -> None:
        cfg = config.resolved()
        rt = runtime or Runtime.create(cfg.device, cfg.amp)
        super().__init__(cfg, run_dir, rt, hooks)
        self.cfg: SearchConfig = cfg
        assert cfg.budget_gflops is not None
        self.budget = float(cfg.budget_gflops)
        self.start(resume, restart)
        try:
            self._build()
            self.begin()
        except BaseException:
            self.lock.release()
            raise

    def _build(self) -> None:
        cfg, rt = self.cfg, self.rt
        self.train, self.val = config_splits(cfg)
        self.data_report = data_summary(rt, self.train, self.val)
        self.train_order = batch_order(self.train, cfg.batch_size, cfg.seed, rt.rank, rt.world)
        self.val_order = BatchOrder(len(self.val), cfg.batch_size, cfg.seed + 1, rt.rank, rt.world)
        self.total = cfg.resolved_steps(self.train_order.steps_per_epoch)
        self.schedules = schedules_of(cfg)
        # before the probe, so that the implementations are timed as the run will take them
        self.allocator = allocator_settings(cfg.keep_freed_memory)
        # auto: both implementations timed at this run's shape (or the cached verdict)
        first = lambda: (self.train.batch(self.train_order.indices(1), rt.device),  # noqa: E731
                         self.val.batch(self.val_order.indices(1), rt.device))  # fmt: skip
        resumed = self.run_dir if self.how == "resume" else None
        self.impl = decide_impl(cfg, rt, first, total=self.total, resumed=resumed)
        # refused here, before the first step, when the batch cannot fit the device's memory
        self.memory_plan = plan_for_run(cfg, rt.device, rt.amp, self.impl.impl)
        sn = Supernet(
            cfg.keypoints,
            cfg.space(),
            gate=cfg.gate,
            alpha_init=cfg.alpha_init,
            impl=self.impl,
            activations=cfg.activations,
        )
        sn.net.recompute = recompute_layers(self.memory_plan)
        self.held = sn.mask.clone()  # CPU copies: what the trace holds
        self.fusion_held = sn.fusion_mask.clone()
        self.supernet: Supernet = self.to_device(sn)  # type: ignore[assignment]
        if cfg.compile:  # each fast layer compiled on its own (recompiled when pruned)
            for layer in self.supernet.net.layers:
                if isinstance(layer, FastMixedLayer):
                    layer.compile()
        self.pruner: CandidatePruner | None = None
        if cfg.prune:
            self.pruner = CandidatePruner(self.held, cfg.prune_threshold, cfg.prune_patience)
        # pruned fast blocks leave parameters unused (the same ones on every rank: the alphas
        # are kept equal); DDP must then look for them in each backward pass
        unused = self.pruner is not None and self.impl.impl == "fused"
        self.model: nn.Module = self.wrap_ddp(self.supernet, find_unused=unused)
        costs = space_costs(cfg.height, cfg.width, cfg.keypoints, cfg.convention)
        self.flops = FlopsTerm(costs)
        self.latency = LatencyBudget.from_config(cfg)  # a latency budget: the hinge's cost
        sn = self.supernet
        self.opt_w = torch.optim.AdamW(
            list(sn.weight_parameters()), lr=cfg.lr_weights, weight_decay=cfg.weight_decay
        )
        self.opt_a = torch.optim.AdamW(
            sn.arch_parameters(), lr=cfg.lr_arch_start, weight_decay=cfg.arch_weight_decay
        )
        self.scaler_w, self.scaler_a = self.rt.grad_scaler(), self.rt.grad_scaler()
        self.sync_checks = 0
        self.pending: list[dict[str, Any]] = []
        self.last_row: dict[str, Any] = {}
        self.writer: TraceWriter | None = None
        held = self.held.to(sn.alpha.device)
        self._held_dev = held

    # -- checkpoints -------------------------------------------------------------------------
    def build_state(self, epoch: int) -> dict[str, Any]:
        """The supernet, alphas, optimisers, scalers, pruner and the spec at this step."""
        sn = self.supernet
        return {
            "state_dict": sn.state_dict(),
            "arch": {
                "alpha": sn.alpha.detach().cpu(),
                "fusion_alpha": sn.fusion_alpha.detach().cpu(),
            },
            "optimizers": {"weights": self.opt_w.state_dict(), "arch": self.opt_a.state_dict()},
            "scalers": {"weights": self.scaler_w.state_dict(), "arch": self.scaler_a.state_dict()},
            "pruner": None if self.pruner is None else self.pruner.state_dict(),
            "spec": spec_to_dict(self.spec()),
        }

    def restore_state(self, ck: dict[str, Any]) -> None:
        """Weights into the supernet, optimiser state onto its parameters, the pruner's masks."""
        self.supernet.load_state_dict(ck["state_dict"])
        self.opt_w.load_state_dict(ck["optimizers"]["weights"])
        self.opt_a.load_state_dict(ck["optimizers"]["arch"])
        self.scaler_w.load_state_dict(ck["scalers"]["weights"])
        self.scaler_a.load_state_dict(ck["scalers"]["arch"])
        if self.pruner is not None and ck.get("pruner") is not None:
            self.pruner.load_state_dict(
                {k: v.cpu() if isinstance(v, Tensor) else v for k, v in ck["pruner"].items()}
            )
            self.supernet.set_live(self.pruner.live)  # moved to the supernet's device there
        self._set_schedule(int(ck["step"]))  # the gates' eps and tau of the step reached

    def open_outputs(self, resume: bool) -> None:
        """``config.yaml`` and the trace writer (the trace cut back to the checkpoint)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        save_config(self.cfg, self.run_dir / CONFIG_NAME)
        if resume:
            for name in (GATES_NAME, SCALARS_NAME):
                truncate_csv(self.run_dir / name, self.step)
        self.writer = TraceWriter(self.run_dir, self.held.numpy(), self.fusion_held.numpy())

    def sync_outputs(self) -> None:
        """fsync the trace."""
        if self.writer is not None:
            self.writer.sync()

    def close_outputs(self) -> None:
        """Close the trace."""
        if self.writer is not None:
            self.writer.close()

    def between(self, s: int, at_checkpoint: bool) -> None:
        """Compare the alphas across ranks every ``sync_check_every`` steps and at checkpoints."""
        if at_checkpoint or s % self.cfg.sync_check_every == 0:
            self._sync_check()

    def _sync_check(self) -> None:
        self.rt.check_same(self.supernet.arch_parameters(), "architecture parameters")
        self.sync_checks += 1

    def epoch_of(self, step: int) -> int:
        """The epoch of a step."""
        return self.train_order.epoch_of(step)

    # -- one step ----------------------------------------------------------------------------
    def _weights_step(self, s: int) -> tuple[Tensor, Tensor]:
        cfg = self.cfg
        x, y, vis = self.train.batch(self.train_order.indices(s), self.rt.device)
        x = self.inputs(s, "weights", x)
        self.opt_w.zero_grad(set_to_none=True)
        self.opt_a.zero_grad(set_to_none=True)
        with self.rt.autocast():
            out = self.model(x)
        loss = heatmap_loss(out, y, vis, cfg.task_loss)
        self.watch(s, "weights step", loss)
        self.scaler_w.scale(loss).backward()
        self.scaler_w.unscale_(self.opt_w)
        norm = nn.utils.clip_grad_norm_(list(self.supernet.weight_parameters()), cfg.grad_clip)
        self.scaler_w.step(self.opt_w)
        self.scaler_w.update()
        return loss.detach(), norm.detach()

    def _arch_step(self, s: int, lam: float) -> dict[str, Any]:
        cfg, sn = self.cfg, self.supernet
        x, y, vis = self.val.batch(self.val_order.indices(s), self.rt.device)
        x = self.inputs(s, "arch", x)
        self.opt_w.zero_grad(set_to_none=True)
        self.opt_a.zero_grad(set_to_none=True)
        before = {
            "alpha": sn.alpha.detach().float().clone(),
            "fusion_alpha": sn.fusion_alpha.detach().float().clone(),
        }
        p = sn.fusion_weights(sample=True)
        with self.rt.autocast():
            out = sn(x, fusion_weights=p)  # not through DDP: only the alphas' gradients
        task = heatmap_loss(out, y, vis, cfg.task_loss)
        w = sn.candidate_weights()
        flops = self.flops(w, p)
        if self.latency is None:
            hinge = flops_penalty(flops, self.budget, lam, cfg.flops_unit)
        else:  # expected latency (s) against the budget (s)
            cost = self.latency.term(w, p)
            hinge = flops_penalty(cost, self.latency.budget_s, lam, cfg.flops_unit)
        loss = task + hinge
        self.watch(s, "architecture step", loss)
        with torch.no_grad():
            probs = sn.fusion_probs()
            mean = self.flops(w, probs)
        params = sn.arch_parameters()
        grads = torch.autograd.grad(self.scaler_a.scale(loss), params)
        self.rt.mean_(list(grads))
        for prm, g in zip(params, grads, strict=True):
            prm.grad = g
        self.scaler_a.unscale_(self.opt_a)
        norm = nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        self.scaler_a.step(self.opt_a)
        self.scaler_a.update()
        self._prune()
        return {
            **before,
            "weights": w.detach().float(),
            "fusion_probs": probs.detach().float(),
            "loss_task": task.detach(),
            "loss_flops": hinge.detach(),
            "loss_total": loss.detach(),
            "flops_expected": flops.detach(),
            "flops_mean": mean.detach(),
            "grad_norm_arch": norm.detach(),
        }

    def _prune(self) -> None:
        """Count closed gates on the updated alphas; prune those closed for long enough."""
        if self.pruner is None:
            return
        with torch.no_grad():
            w = self.supernet.candidate_weights()
        self.pruner.update(w)  # on the device, no host copy: the weights see it at once
        self.supernet.live.copy_(self.pruner.live)  # the fast layers at the next flush

    def _active(self) -> Tensor:
        """Candidates the current discretisation keeps (on the device; :mod:`.discretize`)."""
        sn = self.supernet
        if sn.gate.selection == "argmax":
            return torch.tensor(sn.mask.shape[0], device=sn.alpha.device)
        with torch.no_grad():
            w = sn.candidate_weights().detach().double()
        keep = (w >= self.cfg.threshold) & self._held_dev
        return keep.sum(dim=1).clamp(min=1).sum()

    def _set_schedule(self, s: int) -> dict[str, float]:
        """Set the gates' eps and tau of step ``s`` (a resumed run's at its checkpoint's step:
        the final discretisation reads the gate weights under them); the step's schedules."""
        sched = self.schedules.at(max(s, 1), self.total)
        if s >= 1:
            self.supernet.eps, self.supernet.tau = sched["eps"], sched["tau"]
        return sched

    def run_step(self, s: int) -> None:
        """Search step ``s`` (1-based): a weights step and an architecture step, values kept."""
        sched = self._set_schedule(s)
        sn = self.supernet
        for group in self.opt_a.param_groups:
            group["lr"] = sched["lr_arch"]
        self.model.train()
        loss_train, norm_w = self._weights_step(s)
        arch = self._arch_step(s, sched["lambda"])
        self.step = s
        self.pending.append(
            {
                **arch,
                "step": s,
                "epoch": self.train_order.epoch_of(s),
                "lambda": sched["lambda"],
                "lr_weights": self.opt_w.param_groups[0]["lr"],
                "lr_arch": sched["lr_arch"],
                "tau": sched["tau"],
                "eps": sn.gate.logged_eps(sched["eps"]),
                "loss_train": loss_train,
                "grad_norm_weights": norm_w,
                "active": self._active(),
            }
        )

    def flush(self, upto: int) -> None:
        """Copy the kept values of the steps up to ``upto`` off the device once; write them."""
        if self.pruner is not None and self.impl.impl == "fused":  # the host copy, here
            self.supernet.set_live(self.pruner.live.cpu())  # the fast layers skip the pruned
        rows = [r for r in self.pending if r["step"] <= upto]
        self.pending = []
        if not rows:
            return
        keys = (*_ARRAYS, *_VALUES, *_VALUES2)
        flat = (
            torch.cat([r[k].detach().reshape(-1).to(torch.float64) for r in rows for k in keys])
            .cpu()
            .numpy()
        )
        sizes = [int(rows[0][k].numel()) for k in keys]
        offset = 0
        for r in rows:
            got: dict[str, Any] = {}
            for k, n in zip(keys, sizes, strict=True):
                got[k] = flat[offset : offset + n]
                offset += n
            arrays = {k: got[k].astype(np.float32).reshape(r[k].shape) for k in _ARRAYS}
            scalars = {
                "loss_task": float(got["loss_task"][0]),
                "loss_flops": float(got["loss_flops"][0]),
                "lambda": r["lambda"],
                "flops_expected": float(got["flops_expected"][0]),
                "lr_weights": r["lr_weights"],
                "lr_arch": r["lr_arch"],
                "loss_train": float(got["loss_train"][0]),
                "loss_total": float(got["loss_total"][0]),
                "flops_mean": float(got["flops_mean"][0]),
                "tau": r["tau"],
                "active": int(got["active"][0]),
                "grad_norm_weights": float(got["grad_norm_weights"][0]),
                "grad_norm_arch": float(got["grad_norm_arch"][0]),
            }
            self.last_row = scalars
            if self.writer is not None:
                self.writer.write_step(
                    r["step"], r["epoch"], eps=r["eps"], scalars=scalars, **arrays
                )

    def train_step(self, s: int) -> dict[str, Any]:
        """Search step ``s`` with its trace rows written at once (what a benchmark times).

        Returns:
            The step's scalar row (``scalars.csv`` columns but step, epoch and eps).
        """
        self.run_step(s)
        self.losses = []
        self.flush(s)
        return self.last_row

    def postfix(self) -> dict[str, Any]:
        """Loss, expected GFLOPs and active candidates of the last flushed step."""
        r = self.last_row
        if not r:
            return {}
        return {
            "loss": f"{r['loss_total']:.4f}",
            "gflops": f"{r['flops_mean']:.4f}",
            "active": r["active"],
        }

    # -- the run -----------------------------------------------------------------------------
    def spec(self) -> ArchSpec:
        """The current discretisation as a spec (provenance in ``meta``)."""
        return self.discretization().spec

    def discretization(self) -> Discretization:
        """The current discretisation: the spec and the inputs it was decided from."""
        cfg = self.cfg
        meta = {
            "source": "archtools search",
            "run": self.run_dir.name,
            "step": self.step,
            "budget_gflops": self.budget if self.latency is None else None,
            "seed": cfg.seed,
            "gate_config": cfg.gate,
        }
        return supernet_discretization(
            self.supernet,
            height=cfg.height,
            width=cfg.width,
            threshold=cfg.threshold,
            name=f"search-{self.run_dir.name}",
            meta=meta,
            fit=cfg.fit,
            convention=cfg.convention,
            latency=self.latency,  # a latency budget: the fit is against the latency table
        )

    def final_flops(self) -> float:
        """Expected GFLOPs of the current alphas (fusion at its probabilities)."""
        sn = self.supernet
        with torch.no_grad():
            return float(self.flops(sn.candidate_weights(), sn.fusion_probs()))

    def summary(self, status: str, failure: str | None) -> dict[str, Any]:
        """``run.json`` of the search (module docstring)."""
        cfg = self.cfg
        done_here = self.step - (self.resumed_from[-1] if self.resumed_from else 0)
        here = time.perf_counter() - self.t0
        final = None
        fields: dict[str, Any] = {}
        if status != "failed":  # a failed run's alphas may hold the non-finite values
            spec = self.spec()
            fields = run_fields(spec, cfg)  # the FLOPs term and the fit to the budget
            final_spec_fit = spec.meta.get("fit")  # with a latency budget: expected/fitted ms
            gflops = arch_cost(spec.to_arch(), cfg.height, cfg.width, cfg.keypoints, cfg.convention)
            final = {
                "flops_expected_gflops": round(self.final_flops(), 6),
                "spec_gflops": round(gflops.total_flops / GFLOP, 6),
                "active_candidates": sum(len(lay) for lay in spec.layers),
                "compact_id": spec.compact_id(),
            }
        sn = self.supernet
        return {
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
            "wall_s": round(self.wall(), 3),
            "steps_per_s": round(done_here / here, 4) if here > 0 and done_here > 0 else None,
            "supernet_gflops": round(float(self.flops(sn.mask.float(), sn.fusion_mask.float())), 6),
            "final": final,
            "alpha_sync": {"checks": self.sync_checks, "max_abs_diff": 0.0},
            "resumed_from": self.resumed_from,
            "failure": failure,
            "impl": self.impl.as_dict(),
            "allocator": self.allocator,
            "memory_plan": self.memory_plan,
            **fields,
            **({} if self.latency is None or final is None else {"latency": final_spec_fit}),
        }

    def run(self) -> SearchResult:
        """Train to ``total`` steps, checkpointing; write the final spec and ``run.json``.

        A resumed run that was already complete is returned as it is, nothing written.
        """
        saved = self.loop(f"search {self.cfg.gate}")
        if saved is not None:
            spec = load_spec(self.run_dir / FINAL_SPEC_NAME)
            note = f"the run is already complete ({self.step} steps): nothing was changed"
            return SearchResult(self.run_dir, spec, saved, note)
        self.hooks.phase("discretize", self.step)
        disc = self.discretization()
        spec = disc.spec
        if self.rt.is_main:  # the inputs first: a final spec always has its inputs beside it
            assert disc.inputs is not None
            disc.inputs.write(self.run_dir)
            save_spec(spec, self.run_dir / FINAL_SPEC_NAME)
        self.hooks.phase("report", self.step)
        summary = self.keep_checkpoint(self.write_summary("complete"))
        self.rt.barrier()
        return SearchResult(self.run_dir, spec, summary)


def run_search(
    config: SearchConfig,
    run_dir: str | Path,
    *,
    resume: bool = False,
    restart: bool = False,
    hooks: Hooks | None = None,
) -> SearchResult:
    """Run (or resume, or restart) a search into ``run_dir`` and return its result.

    Under ``torchrun`` every process calls this; rank 0 writes the directory.

    Raises:
        ArchtoolsError: a bad config, or a run directory that cannot be used (or is in use).
        ArchtoolsFailure: a non-finite loss, alphas out of sync across ranks, or SIGTERM
            (:class:`~archtools.search.loop.RunStopped`, after a checkpoint).
    """
    rt = Runtime.create(config.device, config.amp)
    try:
        search = Search(config, run_dir, resume=resume, runtime=rt, restart=restart, hooks=hooks)
        return search.run()
    finally:
        rt.close()

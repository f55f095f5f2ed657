"""Training a discrete network from a spec on the search's data (``archtools train SPEC``).

The same data, batch order, optimiser settings (AdamW, lr 1e-3, clipping at 1.0, the config's
AMP) as the search, and the same loop (:mod:`archtools.search.loop`: run directory and lock,
checkpoints, resume, the non-finite stop, SIGTERM), for one network built by
:func:`archtools.nn.build_network`. It trains at the spec's input size unless the config says
otherwise.

Run directory: ``config.yaml``, ``spec.json`` (the spec trained), ``scalars.csv`` (``step,
epoch, loss_train, lr, grad_norm, loss_val``; ``loss_val`` at checkpoint steps only),
``checkpoints/last.pt``, ``model.pt`` (for ``archtools eval``: ``{"format", "outputs", "state_dict",
"spec", "config", "step", "loss_val"}``, loads with ``weights_only=True``) and ``run.json``.

Example:
    >>> from archtools.search.config import build_train_config
    >>> build_train_config({"resolution": "48x64"}, {"steps": 3}).resolved_steps(10)
    3
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, arch_cost
from archtools.nn.network import build_network
from archtools.search.checkpoint import MODEL_FORMAT, save_checkpoint
from archtools.search.config import CONFIG_NAME, TrainConfig, save_config
from archtools.search.data import BatchOrder, CachedSplit, config_splits, data_summary
from archtools.search.loop import Hooks, RunLoop
from archtools.search.objective import heatmap_loss
from archtools.search.rundir import MODEL_NAME, SPEC_NAME
from archtools.search.runtime import Runtime
from archtools.search.trace import CsvAppender, truncate_csv
from archtools.spec import ArchSpec, save_spec, spec_to_dict

__all__ = ["MODEL_NAME", "SPEC_NAME", "TRAIN_FORMAT", "TrainResult", "Training", "train_network"]

TRAIN_FORMAT = "archtools.train-checkpoint/1"
TRAIN_SCALARS = ("step", "epoch", "loss_train", "lr", "grad_norm", "loss_val")


@dataclass
class TrainResult:
    """A finished training run: its directory, final validation loss and ``run.json``.

    ``note`` is a remark for the user (e.g. that a resumed run was already complete).
    """

    run_dir: Path
    loss_val: float
    summary: dict[str, Any]
    note: str | None = None


def _val_loss(model: nn.Module, split: CachedSplit, rt: Runtime, cfg: TrainConfig) -> float:
    """Mean task loss over the validation split (eval mode; this rank's data only)."""
    model.eval()
    total = torch.zeros((), dtype=torch.float64, device=rt.device)
    count = 0
    with torch.no_grad():
        for start in range(0, len(split), cfg.batch_size):
            idx = list(range(start, min(len(split), start + cfg.batch_size)))
            x, y, w = split.batch(idx, rt.device)
            with rt.autocast():
                out = model(x)
            total += heatmap_loss(out, y, w, cfg.task_loss).double() * len(idx)
            count += len(idx)
    model.train()
    return float(total) / max(1, count)


def train_network(
    spec: ArchSpec,
    config: TrainConfig,
    run_dir: str | Path,
    *,
    resume: bool = False,
    restart: bool = False,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Train the network of ``spec`` into ``run_dir`` (see the module docstring).

    Raises:
        ArchtoolsError: a bad config or run directory, K different from the spec's.
        ArchtoolsFailure: a non-finite loss (``checkpoints/last.pt`` is kept), or SIGTERM.
    """
    cfg, out = config, Path(run_dir)
    if cfg.keypoints != spec.keypoints:
        raise ArchtoolsError(f"the spec has {spec.keypoints} keypoints, the config {cfg.keypoints}")
    rt = Runtime.create(cfg.device, cfg.amp)
    try:
        return Training(spec, cfg, out, rt, resume, restart=restart, hooks=hooks).run()
    finally:
        rt.close()


class Training(RunLoop):
    """One training run of a discrete network (see :func:`train_network`); :meth:`run` does it.

    Args:
        spec: the architecture.
        cfg: the training config.
        out: the run directory.
        rt: device and processes.
        resume: continue from ``checkpoints/last.pt``.
        restart: discard a previous run in ``out`` and start over.
        hooks: test-only callbacks (:class:`~archtools.search.loop.Hooks`).
    """

    kind = "train"
    checkpoint_format = TRAIN_FORMAT

    def __init__(
        self,
        spec: ArchSpec,
        cfg: TrainConfig,
        out: Path,
        rt: Runtime,
        resume: bool,
        *,
        restart: bool = False,
        hooks: Hooks | None = None,
    ) -> None:
        super().__init__(cfg, out, rt, hooks)
        self.cfg: TrainConfig = cfg
        self.spec, self.out = spec, Path(out)
        self.start(resume, restart)
        try:
            self.train, self.val = config_splits(cfg)
            self.data_report = data_summary(rt, self.train, self.val)
            self.order = BatchOrder(len(self.train), cfg.batch_size, cfg.seed, rt.rank, rt.world)
            self.total = cfg.resolved_steps(self.order.steps_per_epoch)
            self.net = self.to_device(build_network(spec))
            self.model: nn.Module = self.wrap_ddp(self.net)
            self.opt = torch.optim.AdamW(
                self.net.parameters(), lr=cfg.lr_weights, weight_decay=cfg.weight_decay
            )
            self.scaler = rt.grad_scaler()
            self.loss_val = float("nan")
            self.log: CsvAppender | None = None
            self.pending: list[tuple[int, Tensor, Tensor, float]] = []
            self.vals: dict[int, float] = {}
            self.last_loss = float("nan")
            self.begin()
        except BaseException:
            self.lock.release()
            raise

    # -- checkpoints -------------------------------------------------------------------------
    def build_state(self, epoch: int) -> dict[str, Any]:
        """The network, optimiser, scaler, validation loss and spec."""
        return {
            "state_dict": self.net.state_dict(),
            "optimizers": {"weights": self.opt.state_dict()},
            "scalers": {"weights": self.scaler.state_dict()},
            "loss_val": self.loss_val,
            "spec": spec_to_dict(self.spec),
        }

    def restore_state(self, ck: dict[str, Any]) -> None:
        """Weights into the network, optimiser state onto its parameters."""
        self.net.load_state_dict(ck["state_dict"])
        self.opt.load_state_dict(ck["optimizers"]["weights"])
        self.scaler.load_state_dict(ck["scalers"]["weights"])
        self.loss_val = float(ck.get("loss_val", float("nan")))

    def open_outputs(self, resume: bool) -> None:
        """``config.yaml``, ``spec.json`` and the scalar log (cut back on resume)."""
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        save_config(self.cfg, out / CONFIG_NAME)
        save_spec(self.spec, out / SPEC_NAME)
        if resume:
            truncate_csv(out / "scalars.csv", self.step)
        self.log = CsvAppender(out / "scalars.csv", TRAIN_SCALARS)

    def sync_outputs(self) -> None:
        """fsync the scalar log."""
        if self.log is not None:
            self.log.sync()

    def close_outputs(self) -> None:
        """Close the scalar log."""
        if self.log is not None:
            self.log.close()

    def epoch_of(self, step: int) -> int:
        """The epoch of a step."""
        return self.order.epoch_of(max(1, step))

    def summary(self, status: str, failure: str | None) -> dict[str, Any]:
        """``run.json`` of a training run."""
        cfg = self.cfg
        flops = arch_cost(self.spec.to_arch(), cfg.height, cfg.width, cfg.keypoints, cfg.convention)
        return {
            "status": status,
            "spec": self.spec.name,
            "compact_id": self.spec.compact_id(),
            "gflops": round(flops.total_flops / GFLOP, 6),
            "input": {"height": cfg.height, "width": cfg.width},
            "steps_done": self.step,
            "steps_total": self.total,
            "world_size": self.rt.world,
            "device": str(self.rt.device),
            "amp": self.rt.amp,
            "wall_s": round(self.wall(), 3),
            "loss_val": None if self.loss_val != self.loss_val else round(self.loss_val, 6),
            "failure": failure,
        }

    # -- one step ----------------------------------------------------------------------------
    def run_step(self, s: int) -> None:
        """One optimiser step (1-based ``s``); the loss and norm stay on the device."""
        cfg = self.cfg
        x, y, w = self.train.batch(self.order.indices(s), self.rt.device)
        x = self.inputs(s, "train", x)
        self.opt.zero_grad(set_to_none=True)
        with self.rt.autocast():
            out = self.model(x)
        loss = heatmap_loss(out, y, w, cfg.task_loss)
        self.watch(s, "", loss)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.opt)
        norm = nn.utils.clip_grad_norm_(self.net.parameters(), cfg.grad_clip)
        self.scaler.step(self.opt)
        self.scaler.update()
        self.step = s
        lr = float(self.opt.param_groups[0]["lr"])
        self.pending.append((s, loss.detach(), norm.detach(), lr))

    def flush(self, upto: int) -> None:
        """Write the rows of the kept steps up to ``upto`` (one copy off the device)."""
        rows = [r for r in self.pending if r[0] <= upto]
        self.pending = []
        if not rows:
            return
        flat = (
            torch.stack([t.to(torch.float64) for _, loss, norm, _ in rows for t in (loss, norm)])
            .cpu()
            .tolist()
        )
        at_ck = upto % self.cfg.checkpoint_every == 0 or upto == self.total
        if at_ck and upto == self.step:  # a checkpoint step: validate before logging it
            self.loss_val = _val_loss(self.model, self.val, self.rt, self.cfg)
        out = []
        for i, (s, _, _, lr) in enumerate(rows):
            val: float | str = self.loss_val if (s == upto and at_ck and upto == self.step) else ""
            out.append((s, self.order.epoch_of(s), flat[2 * i], lr, flat[2 * i + 1], val))
        self.last_loss = flat[-2]
        if self.log is not None:
            self.log.write_rows(out)

    def train_step(self, s: int) -> tuple[float, float]:
        """One step with its row written at once (what a benchmark times); (loss, norm)."""
        self.run_step(s)
        self.losses = []
        _, loss, norm, _ = self.pending[-1]
        self.flush(s)
        return float(loss), float(norm)

    def postfix(self) -> dict[str, Any]:
        """The last flushed loss."""
        return {"loss": f"{self.last_loss:.4f}"}

    def run(self) -> TrainResult:
        """Train to the last step, checkpointing; write ``model.pt`` and ``run.json``."""
        saved = self.loop("train")
        if saved is not None:
            note = f"the run is already complete ({self.step} steps): nothing was changed"
            return TrainResult(self.out, float(saved.get("loss_val") or "nan"), saved, note)
        cfg = self.cfg
        if self.rt.is_main:
            final = {
                "format": MODEL_FORMAT,
                "state_dict": self.net.state_dict(),
                "spec": spec_to_dict(self.spec),
                "config": cfg.to_dict(),
                "step": self.step,
                "loss_val": self.loss_val,
                # what the head's maps are, for `archtools eval` decoding: KL-trained maps are
                # logits of a spatial softmax, MSE-trained ones are heatmaps
                "outputs": "logits" if cfg.task_loss == "kl" else "heatmap",
            }
            save_checkpoint(final, self.out / MODEL_NAME)
        summary = self.keep_checkpoint(self.write_summary("complete"))
        self.rt.barrier()
        return TrainResult(self.out, self.loss_val, summary)

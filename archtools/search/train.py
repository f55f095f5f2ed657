"""Training a discrete network from a spec on the search's data (``archtools train SPEC``).

The same data layouts and the same loop as the search (:mod:`archtools.search.loop`: run
directory and lock, checkpoints, resume, the non-finite stop, SIGTERM), for one network built by
:func:`archtools.nn.build_network`, with the recipe of :class:`~archtools.search.config.
TrainConfig` (measured in ``reports/train-synthetic.md``): synthetic scenes streamed from
``(data_seed, index)`` so that no scene is seen twice (``train_size: null``), batch 16, AdamW
with clipping at 1.0 and the one-cycle learning rate to 4e-3 (:func:`archtools.search.
schedules.lr_at`, a pure function of the step), the KL heatmap loss, and the fusion's four
projections balanced to unit std on the first batch before the first step (``fusion_init:
balanced``, :func:`archtools.nn.network.balance_fusion_inputs`). It trains at the spec's input
size unless the config says otherwise.

At every checkpoint the network is scored on the validation split (synthetic: scenes of the
validation range, which training never draws, :data:`archtools.data.synthetic.SCENE_RANGES`):
the task loss, the mean keypoint error in original-image pixels (argmax decoding) and, for
samples with a pose, the ADD(-S) accuracy at 0.1 x diameter (EPnP + refinement,
:mod:`archtools.pose.evaluate`). With ``select: best`` (default) the weights of the checkpoint
with the lowest keypoint error are kept (inside ``checkpoints/last.pt``, so that a resumed run
keeps the same ones) and become ``model.pt``; ``select: last`` keeps the last step's.

Run directory: ``config.yaml``, ``spec.json`` (the spec trained), ``scalars.csv`` (``step,
epoch, loss_train, lr, grad_norm, loss_val, kp_err_px, add_s``; the last three at checkpoint
steps only), ``checkpoints/last.pt``, ``model.pt`` (for
``archtools eval``: ``{"format", "outputs", "state_dict", "spec", "config", "step",
"loss_val", "kp_err_px", "add_s"}``, loads with ``weights_only=True``) and ``run.json``
(``recipe``: the schedule, data and selection; ``best``: the step and scores kept).

Example:
    >>> from archtools.search.config import build_train_config
    >>> build_train_config({"resolution": "48x64"}, {"steps": 3}).resolved_steps(10)
    3
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor, nn

from archtools.data.sample import Sample
from archtools.errors import ArchtoolsError
from archtools.flops import GFLOP, arch_cost
from archtools.nn.network import Network, balance_fusion_inputs, build_network
from archtools.pose.decode import Kind, heatmaps_to_keypoints
from archtools.pose.evaluate import evaluate_sample
from archtools.search.checkpoint import MODEL_FORMAT, save_checkpoint
from archtools.search.config import CONFIG_NAME, TrainConfig, save_config
from archtools.search.data import CachedSplit, batch_order, config_splits, data_summary
from archtools.search.loop import Hooks, RunLoop
from archtools.search.objective import heatmap_loss
from archtools.search.rundir import MODEL_NAME, SPEC_NAME
from archtools.search.runtime import Runtime
from archtools.search.schedules import lr_at
from archtools.search.trace import CsvAppender, truncate_csv
from archtools.spec import ArchSpec, save_spec, spec_to_dict

__all__ = ["MODEL_NAME", "SPEC_NAME", "TRAIN_FORMAT", "TrainResult", "Training", "train_network"]

TRAIN_FORMAT = "archtools.train-checkpoint/1"
TRAIN_SCALARS = (
    "step", "epoch", "loss_train", "lr", "grad_norm", "loss_val", "kp_err_px", "add_s",
)  # fmt: skip
ADD_S_THRESHOLD = 0.1
"""ADD(-S) threshold of the validation scores, as a fraction of the diameter."""


@dataclass
class TrainResult:
    """A finished training run: its directory, final validation loss and ``run.json``.

    ``note`` is a remark for the user (e.g. that a resumed run was already complete).
    """

    run_dir: Path
    loss_val: float
    summary: dict[str, Any]
    note: str | None = None


def _scoring_sample(s: Sample) -> Sample:
    """``s`` without its image (what scoring keeps of a validation sample)."""
    return dataclasses.replace(s, image=np.zeros((0, 0, 3), np.uint8))


def validate(
    model: nn.Module,
    split: CachedSplit,
    rt: Runtime,
    cfg: TrainConfig,
    samples: list[Sample],
) -> dict[str, float]:
    """The validation scores: ``loss_val``, ``kp_err_px`` and ``add_s`` (module docstring).

    ``samples`` are the split's samples without images, in item order (:func:`_scoring_sample`):
    the keypoints are decoded from the network's maps in input pixels and mapped back through
    each sample's crop. ``add_s`` is NaN when no sample has a pose.
    """
    model.eval()
    total = torch.zeros((), dtype=torch.float64, device=rt.device)
    kind: Kind = "logits" if cfg.task_loss == "kl" else "heatmap"
    errors: list[float] = []
    correct: list[bool] = []
    with torch.no_grad():
        for start in range(0, len(split), cfg.batch_size):
            idx = list(range(start, min(len(split), start + cfg.batch_size)))
            x, y, w = split.batch(idx, rt.device)
            with rt.autocast():
                out = model(x)
            total += heatmap_loss(out, y, w, cfg.task_loss).double() * len(idx)
            xy, _ = heatmaps_to_keypoints(
                out.float().cpu().numpy().astype(np.float64), cfg.height, cfg.width,
                method="argmax", kind=kind,
            )  # fmt: skip
            for i, kp in zip(idx, xy, strict=True):
                s = samples[i]
                kp_orig = kp if s.crop is None else s.crop.to_original(kp)
                if s.has_pose:
                    rec = evaluate_sample(s, kp_orig, threshold=ADD_S_THRESHOLD)
                    errors.append(rec.keypoint_error_px)
                    correct.append(rec.correct)
                else:
                    diff = np.asarray(kp_orig) - s.keypoints_original
                    errors.append(float(np.linalg.norm(diff, axis=1).mean()))
    model.train()
    return {
        "loss_val": float(total) / max(1, len(split)),
        "kp_err_px": float(np.mean(errors)) if errors else float("nan"),
        "add_s": float(np.mean(correct)) if correct else float("nan"),
    }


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


def _round(v: Any) -> float | None:
    """A score for JSON: rounded to 6 digits, NaN as None."""
    return None if v is None or v != v else round(float(v), 6)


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
            self.order = batch_order(self.train, cfg.batch_size, cfg.seed, rt.rank, rt.world)
            self.total = cfg.resolved_steps(self.order.steps_per_epoch)
            self.net = self.to_device(build_network(spec))
            self.fusion_scales: list[float] | None = None
            if cfg.fusion_init == "balanced":  # a resumed run's checkpoint overwrites it
                x0, _, _ = self.train.batch(self.order.indices(1), rt.device)
                self.fusion_scales = balance_fusion_inputs(cast(Network, self.net.train()), x0)
            if cfg.channels_last and rt.device.type == "cpu":  # CUDA: to_device did it
                self.net = self.net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
            self.model: nn.Module = self.wrap_ddp(self.net)
            if cfg.compile:  # the same parameters: checkpoints and model.pt are the plain net's
                self.model = cast(nn.Module, torch.compile(self.model))
            self.opt = torch.optim.AdamW(
                self.net.parameters(), lr=cfg.lr_weights, weight_decay=cfg.weight_decay
            )
            self.scaler = rt.grad_scaler()
            self.loss_val = float("nan")
            self.scores: dict[str, float] = {}
            self.best: dict[str, Any] | None = None  # step and scores of the kept weights
            self.best_state: dict[str, Tensor] | None = None
            self._val_samples: list[Sample] | None = None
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
            "best": self.best,
            "best_state_dict": self.best_state,
            "spec": spec_to_dict(self.spec),
        }

    def restore_state(self, ck: dict[str, Any]) -> None:
        """Weights into the network, optimiser state onto its parameters."""
        self.net.load_state_dict(ck["state_dict"])
        self.opt.load_state_dict(ck["optimizers"]["weights"])
        self.scaler.load_state_dict(ck["scalers"]["weights"])
        self.loss_val = float(ck.get("loss_val", float("nan")))
        best = ck.get("best")
        self.best = dict(best) if isinstance(best, dict) else None
        state = ck.get("best_state_dict")
        self.best_state = dict(state) if isinstance(state, dict) else None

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
            "loss_val": _round(self.loss_val),
            "scores": {k: _round(v) for k, v in self.scores.items()},
            "best": self.best,
            "recipe": {
                "lr_schedule": cfg.lr_schedule,
                "lr_peak": cfg.lr_weights,
                "lr_warmup": cfg.lr_warmup,
                "lr_last": lr_at(
                    cfg.lr_schedule, cfg.lr_weights, max(1, self.step), self.total, cfg.lr_warmup
                ),
                "batch_size": cfg.batch_size,
                "task_loss": cfg.task_loss,
                "heatmap_sigma": cfg.heatmap_sigma,
                "train_scenes": "streamed" if self.train.streamed else len(self.train),
                "scenes_seen": self.step * cfg.batch_size * self.rt.world,
                "val_scenes": len(self.val),
                "select": cfg.select,
                "fusion_init": cfg.fusion_init,
                "fusion_scales": None if self.fusion_scales is None
                else [round(k, 6) for k in self.fusion_scales],
            },
            "failure": failure,
        }

    # -- one step ----------------------------------------------------------------------------
    def run_step(self, s: int) -> None:
        """One optimiser step (1-based ``s``); the loss and norm stay on the device."""
        cfg = self.cfg
        x, y, w = self.train.batch(self.order.indices(s), self.rt.device)
        x = self.inputs(s, "train", x)
        if cfg.channels_last and self.rt.device.type == "cpu":
            x = x.contiguous(memory_format=torch.channels_last)
        self.opt.zero_grad(set_to_none=True)
        lr = lr_at(cfg.lr_schedule, cfg.lr_weights, s, self.total, cfg.lr_warmup)
        for group in self.opt.param_groups:
            group["lr"] = lr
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
        scored = at_ck and upto == self.step
        if scored:  # a checkpoint step: validate before logging it
            self.score(upto)
        out = []
        for i, (s, _, _, lr) in enumerate(rows):
            vals: tuple[float | str, ...] = ("", "", "")
            if s == upto and scored:
                sc = self.scores
                vals = (sc["loss_val"], sc["kp_err_px"], sc["add_s"])
            out.append((s, self.order.epoch_of(s), flat[2 * i], lr, flat[2 * i + 1], *vals))
        self.last_loss = flat[-2]
        if self.log is not None:
            self.log.write_rows(out)

    def score(self, step: int) -> None:
        """Validate at ``step``; keep the weights when the keypoint error is the lowest yet."""
        if self._val_samples is None:
            seq = self.val.items.samples
            self._val_samples = [_scoring_sample(seq[i]) for i in range(len(seq))]
        self.scores = validate(self.model, self.val, self.rt, self.cfg, self._val_samples)
        self.loss_val = self.scores["loss_val"]
        err = self.scores["kp_err_px"]
        if self.cfg.select == "best" and (
            self.best is None or not (err >= float(self.best["kp_err_px"]))
        ):
            self.best = {"step": step, **{k: _round(v) for k, v in self.scores.items()}}
            self.best_state = {
                k: v.detach().to("cpu", copy=True) for k, v in self.net.state_dict().items()
            }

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
            kept = self.best if self.best_state is not None else None
            scores = kept or {"step": self.step, **self.scores}
            final = {
                "format": MODEL_FORMAT,
                "state_dict": self.best_state if kept else self.net.state_dict(),
                "spec": spec_to_dict(self.spec),
                "config": cfg.to_dict(),
                "step": int(scores["step"]),
                "loss_val": scores.get("loss_val", self.loss_val),
                "kp_err_px": scores.get("kp_err_px"),
                "add_s": scores.get("add_s"),
                # what the head's maps are, for `archtools eval` decoding: KL-trained maps are
                # logits of a spatial softmax, MSE-trained ones are heatmaps
                "outputs": "logits" if cfg.task_loss == "kl" else "heatmap",
            }
            save_checkpoint(final, self.out / MODEL_NAME)
        summary = self.keep_checkpoint(self.write_summary("complete"))
        self.rt.barrier()
        return TrainResult(self.out, self.loss_val, summary)

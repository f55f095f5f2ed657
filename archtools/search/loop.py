"""The training loop that ``archtools search`` and ``archtools train`` share.

:class:`RunLoop` does what both runs do; a subclass (:class:`~archtools.search.trainer.Search`,
:class:`~archtools.search.train.Training`) builds its model and says what one step is:

- **run directory**: the run's :class:`~archtools.search.rundir.RunLock` (rank 0), the start
  rules of :func:`~archtools.search.rundir.prepare_run_dir` (fresh, ``resume``, ``restart``);
- **seeding** (torch, numpy, Python) and the runtime: threads, device, DDP
  (:meth:`RunLoop.wrap_ddp`), AMP (:meth:`Runtime.autocast`, the loss scalers), the CUDA
  settings of the config (:func:`apply_cuda_settings`, on CUDA only);
- **the non-finite stop**: the step's losses stay on the device; every ``log_every`` steps (and
  before every checkpoint) they are copied once, and the first non-finite one on any rank
  stops the run with an :class:`~archtools.errors.ArchtoolsFailure` naming its step (the rows
  before it are written, ``checkpoints/last.pt`` is left as it was: the last good one);
- **checkpoints and resume**: ``checkpoints/last.pt`` every ``checkpoint_every`` steps and at
  the end; a resume loads it to the CPU (``weights_only``) and moves each part explicitly: the
  weights into the model, the optimiser state onto its parameters' device (``load_state_dict``
  does that), the torch/numpy RNG states stay CPU tensors, each rank's CUDA RNG state goes to
  its device. A resume of a finished run changes nothing (``RunLoop.finished``);
- **the final checkpoint**: a finished run keeps what ``keep_checkpoint`` says of
  ``checkpoints/last.pt`` (:func:`keep_final_checkpoint`): ``weights`` (the default: the
  weights alone, the optimiser and scaler state dropped), ``last`` (all of it) or ``none``;
  ``run.json``'s ``checkpoint`` states it with the sizes before and after. A resume of the
  finished run still says that it is complete;
- **SIGTERM** (a preempted job): the loop ends the step it is in (under DDP the ranks agree
  at the next ``log_every`` step), writes a checkpoint and stops with :class:`RunStopped`;
  ``--resume`` continues.

Test-only faults are :class:`Hooks`, an argument of the loop, never a config key.

Example:
    >>> import torch
    >>> x = torch.ones(2)
    >>> Hooks().batch(3, "weights", x) is x
    True
"""

from __future__ import annotations

import json
import random
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar, cast

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.io import atomic_write_text
from archtools.search.checkpoint import (
    last_checkpoint_path,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from archtools.search.config import RunConfig
from archtools.search.rundir import RUN_FORMAT, RUN_NAME, RunLock, Start, prepare_run_dir
from archtools.search.runtime import Runtime

OPTIMIZER_KEYS = ("optimizers", "scalers")
"""Checkpoint entries only a run that goes on needs (``keep_checkpoint: weights`` drops them)."""


def keep_final_checkpoint(run_dir: str | Path, keep: str) -> dict[str, Any]:
    """Trim a finished run's ``checkpoints/last.pt`` to what ``keep`` says; what was done.

    Args:
        run_dir: the run directory.
        keep: ``last`` (keep it all), ``weights`` (drop :data:`OPTIMIZER_KEYS`) or ``none``.

    Returns:
        ``{"keep", "path", "bytes_before", "bytes_after"}`` (``path`` None once removed).
    """
    path = last_checkpoint_path(run_dir)
    before = path.stat().st_size if path.is_file() else 0
    if keep == "none":
        path.unlink(missing_ok=True)
        if path.parent.is_dir() and not any(path.parent.iterdir()):
            path.parent.rmdir()
    elif keep == "weights" and path.is_file():
        ck = load_checkpoint(path)
        if any(k in ck for k in OPTIMIZER_KEYS):
            for k in OPTIMIZER_KEYS:
                ck.pop(k, None)
            save_checkpoint(ck, path)  # atomic: the full one stays until this one is whole
    after = path.stat().st_size if path.is_file() else 0
    where = str(path.relative_to(Path(run_dir))) if path.is_file() else None
    return {"keep": keep, "path": where, "bytes_before": before, "bytes_after": after}


class RunStopped(ArchtoolsFailure):
    """The run was asked to stop (SIGTERM); a checkpoint of the step reached was written."""


@dataclass
class Hooks:
    """Callbacks into the loop, for tests (fault injection); the defaults change nothing.

    Attributes:
        on_batch: ``(step, phase, x) -> x`` applied to each input batch (``phase``:
            ``weights`` or ``arch`` in a search, ``train`` in a training run).
        after_step: ``(step) -> None`` called after each step (after its checkpoint).
        on_phase: ``(phase, step) -> None`` called as a run enters a phase after its last step:
            ``discretize`` (before the final spec is built) and ``report`` (``final_spec.json``
            written, ``run.json`` not yet).
    """

    on_batch: Callable[[int, str, Tensor], Tensor] | None = None
    after_step: Callable[[int], None] | None = None
    on_phase: Callable[[str, int], None] | None = None

    def batch(self, step: int, phase: str, x: Tensor) -> Tensor:
        """``on_batch`` applied to ``x`` (``x`` itself without one)."""
        return x if self.on_batch is None else self.on_batch(step, phase, x)

    def phase(self, name: str, step: int) -> None:
        """``on_phase(name, step)``, when there is one."""
        if self.on_phase is not None:
            self.on_phase(name, step)


def seed_everything(seed: int) -> None:
    """Seed torch, numpy and Python's generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def apply_cuda_settings(cfg: RunConfig, device: torch.device) -> None:
    """``cudnn_benchmark`` and ``matmul_precision`` of the config, on CUDA only."""
    if device.type != "cuda":
        return
    torch.backends.cudnn.benchmark = cfg.cudnn_benchmark
    torch.set_float32_matmul_precision(cfg.matmul_precision)
    torch.backends.cudnn.allow_tf32 = cfg.matmul_precision != "highest"


class _Termination:
    """Whether SIGTERM arrived (set by the handler :func:`_on_sigterm` installs)."""

    requested = False


_PENDING_STOP = threading.Event()


def request_stop() -> None:
    """Ask the next loop to stop after its first step, as SIGTERM inside it would.

    For a stop asked for where no loop listens (e.g. between a study run's search and its
    training, :func:`archtools.study.slurm._stop_the_loop`): it is kept until a loop starts,
    instead of being lost.
    """
    _PENDING_STOP.set()


@contextmanager
def _on_sigterm() -> Iterator[_Termination]:
    flag = _Termination()
    if _PENDING_STOP.is_set():  # asked for before this loop listened
        _PENDING_STOP.clear()
        flag.requested = True

    def handler(signum: int, frame: FrameType | None) -> None:
        flag.requested = True

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: no handler can be installed
        yield flag
        return
    try:
        yield flag
    finally:
        signal.signal(signal.SIGTERM, previous)


def first_bad(losses: list[tuple[int, str, Tensor]]) -> tuple[int, str, float] | None:
    """The first ``(step, phase, value)`` whose loss is not finite, copied off the device once.

    Example:
        >>> first_bad([(1, "w", torch.tensor(1.0)), (2, "a", torch.tensor(float("inf")))])
        (2, 'a', inf)
    """
    if not losses:
        return None
    values = torch.stack([t.detach().reshape(()).to(torch.float64) for _, _, t in losses]).cpu()
    bad = (~torch.isfinite(values)).nonzero()
    if len(bad) == 0:
        return None
    i = int(bad[0, 0])
    return losses[i][0], losses[i][1], float(values[i])


class RunLoop:
    """The shared part of a run (module docstring); subclasses fill in the hooks below.

    A subclass's ``__init__`` calls :meth:`start` (run directory, seeding), builds its model
    and optimisers, then :meth:`begin` (resume, outputs). It implements :meth:`build_state`,
    :meth:`restore_state`, :meth:`open_outputs`, :meth:`close_outputs`, :meth:`run_step`,
    :meth:`flush`, :meth:`summary` and :meth:`result`.

    Args:
        cfg: the run's config.
        run_dir: the run directory.
        rt: device and processes.
        hooks: test-only callbacks.
    """

    kind: ClassVar[str] = "run"
    checkpoint_format: ClassVar[str] = ""

    def __init__(self, cfg: RunConfig, run_dir: str | Path, rt: Runtime, hooks: Hooks | None):
        self.cfg, self.run_dir, self.rt = cfg, Path(run_dir), rt
        self.hooks = hooks or Hooks()
        self.t0 = time.perf_counter()
        self.step = 0
        self.total = 0
        self.wall_before = 0.0
        self.resumed_from: list[int] = []
        self.finished = False
        self.lock = RunLock(self.run_dir)
        self.how: Start = "fresh"
        self.losses: list[tuple[int, str, Tensor]] = []
        self.data_report: dict[str, Any] | None = None  # set by subclasses after the splits

    # -- set-up ------------------------------------------------------------------------------
    def start(self, resume: bool, restart: bool) -> None:
        """Threads and CUDA settings; rank 0 locks and checks the run directory; seeding."""
        cfg, rt = self.cfg, self.rt
        if cfg.num_threads is not None:
            torch.set_num_threads(cfg.num_threads)
        apply_cuda_settings(cfg, rt.device)
        refused: ArchtoolsError | None = None
        if rt.is_main:
            try:
                self.lock.acquire()
                self.how = prepare_run_dir(self.run_dir, resume, restart)
            except ArchtoolsError as exc:
                self.lock.release()
                refused = exc
        if rt.any_rank(refused is not None):  # every rank waits for rank 0's look
            raise refused or ArchtoolsError("rank 0 refused the run directory", str(self.run_dir))
        self.how = "resume" if resume else ("restart" if restart else "fresh")
        seed_everything(cfg.seed)

    def begin(self) -> None:
        """Resume from the checkpoint when asked; open the outputs unless the run is done."""
        if self.how == "resume":
            path = last_checkpoint_path(self.run_dir)
            ck = load_checkpoint(path) if path.is_file() else None  # to the CPU
            if ck is not None and ck.get("format") != self.checkpoint_format:
                raise ArchtoolsError(f"not a {self.kind} checkpoint", where=str(path))
            if ck is None or not all(k in ck for k in OPTIMIZER_KEYS):
                # a finished run's trimmed checkpoint (keep_checkpoint): nothing to go on with
                if not self.rt.any_rank(self._complete()):
                    raise ArchtoolsError(
                        "the checkpoint holds no optimiser state (keep_checkpoint) and the run "
                        "is not complete: pass --restart to start it over",
                        where=str(path),
                    )
                done = int(ck["step"]) if ck is not None else self._steps_done()
                if done < self.total:
                    raise ArchtoolsError(
                        f"the run is complete at step {done} and kept "
                        f"{'its weights only' if ck is not None else 'no checkpoint'} "
                        f"(keep_checkpoint: {self.cfg.keep_checkpoint}): it cannot go on to step "
                        f"{self.total} as if never stopped; run with keep_checkpoint: last to "
                        "extend a run later, or pass --restart",
                        where=str(path),
                    )
                self.step = done
                self.finished = True
            else:
                self.restore(ck)
                self.finished = self.rt.any_rank(self.step >= self.total and self._complete())
        if not self.finished and self.rt.is_main:
            self.open_outputs(resume=self.how == "resume")
        self.rt.barrier()

    def _steps_done(self) -> int:
        """``run.json``'s ``steps_done`` (0 when unreadable)."""
        try:
            saved = json.loads((self.run_dir / RUN_NAME).read_text(encoding="utf-8"))
            return int(saved["steps_done"])
        except (OSError, ValueError, KeyError, TypeError):
            return 0

    def _complete(self) -> bool:
        if not self.rt.is_main:
            return False
        try:
            summary = json.loads((self.run_dir / RUN_NAME).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return isinstance(summary, dict) and summary.get("status") == "complete"

    def wrap_ddp(self, module: nn.Module, find_unused: bool = False) -> nn.Module:
        """``module`` in DistributedDataParallel under a process group, else itself."""
        if self.rt.world == 1:
            return module
        ids = [self.rt.device.index] if self.rt.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(
            module, device_ids=ids, find_unused_parameters=find_unused
        )

    def to_device(self, module: nn.Module) -> nn.Module:
        """``module`` on the run's device (channels-last on CUDA when the config says so)."""
        module = module.to(self.rt.device)
        if self.rt.device.type == "cuda" and self.cfg.channels_last:
            module = module.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        return module

    def inputs(self, step: int, phase: str, x: Tensor) -> Tensor:
        """An input batch as the model takes it (channels-last on CUDA if so configured)."""
        if self.rt.device.type == "cuda" and self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.hooks.batch(step, phase, x)

    # -- checkpoints -------------------------------------------------------------------------
    def wall(self) -> float:
        """Seconds of training so far, over every resumed part."""
        return self.wall_before + time.perf_counter() - self.t0

    def checkpoint(self, epoch: int) -> None:
        """Write ``checkpoints/last.pt`` (rank 0; the CUDA RNG states gathered from each rank)."""
        dev = self.rt.device
        mine = torch.cuda.get_rng_state(dev) if dev.type == "cuda" else None
        cuda = [t for t in self.rt.gather_objects(mine) if isinstance(t, Tensor)]
        if not self.rt.is_main:
            return
        self.sync_outputs()  # the logs reach this step before the checkpoint says so
        state = {
            "format": self.checkpoint_format,
            **self.build_state(epoch),
            "step": self.step,
            "epoch": epoch,
            "wall_s": self.wall(),
            "resumed_from": list(self.resumed_from),
            "rng": rng_state(cuda),
            "config": self.cfg.to_dict(),
        }
        save_checkpoint(state, last_checkpoint_path(self.run_dir))

    def restore(self, ck: dict[str, Any]) -> None:
        """Restore a checkpoint loaded anywhere: the subclass's part, then step and RNGs."""
        self.restore_state(ck)
        self.step = int(ck["step"])
        self.wall_before = float(ck.get("wall_s", 0.0))
        self.resumed_from = [*ck.get("resumed_from", []), self.step]
        set_rng_state(ck["rng"], self.rt.device, self.rt.rank)

    # -- the non-finite stop -----------------------------------------------------------------
    def watch(self, step: int, phase: str, loss: Tensor) -> None:
        """Keep a step's loss (on the device) for the next check."""
        self.losses.append((step, phase, loss.detach()))

    def check_finite(self) -> tuple[int, str, float] | None:
        """Check the kept losses (a collective); the first bad ``(step, phase, value)`` over
        every rank, or None."""
        mine = first_bad(self.losses) if self.losses else None
        self.losses = []
        if self.rt.world == 1:
            return mine
        found = [cast(tuple[int, str, float], b) for b in self.rt.gather_objects(mine) if b]
        return min(found) if found else None

    def stop_nonfinite(self, step: int, phase: str, value: float) -> None:
        """Write the failed summary and raise.

        Raises:
            ArchtoolsFailure: always, naming the step and the checkpoint kept.
        """
        ck = last_checkpoint_path(self.run_dir)
        kept = (
            f"the last good checkpoint is {ck}" if ck.is_file() else "no checkpoint was written yet"
        )
        what = f" in the {phase}" if phase else ""
        message = f"non-finite loss ({value:.4g}){what} at step {step}: the run stopped; {kept}"
        self.write_summary("failed", failure=message)
        raise ArchtoolsFailure(message)

    # -- the run -----------------------------------------------------------------------------
    def keep_checkpoint(self, summary: dict[str, Any]) -> dict[str, Any]:
        """After the complete ``run.json``: trim the final checkpoint (``keep_checkpoint``) and
        state it, with the sizes, in ``run.json``'s ``checkpoint`` (rank 0); the summary."""
        if not self.rt.is_main:
            return summary
        kept = keep_final_checkpoint(self.run_dir, self.cfg.keep_checkpoint)
        summary = {**summary, "checkpoint": kept}
        atomic_write_text(self.run_dir / RUN_NAME, json.dumps(summary, indent=2) + "\n")
        return summary

    def write_summary(self, status: str, failure: str | None = None) -> dict[str, Any]:
        """``run.json`` (rank 0 writes it); returns it."""
        summary = {"format": RUN_FORMAT, "kind": self.kind, **self.summary(status, failure)}
        if self.data_report is not None:  # what the data check found (skipped items)
            summary["data"] = self.data_report
        if self.rt.is_main:
            atomic_write_text(self.run_dir / RUN_NAME, json.dumps(summary, indent=2) + "\n")
        return summary

    def epoch_of(self, step: int) -> int:
        """The epoch of a step (subclasses know their batch order)."""
        raise NotImplementedError

    def loop(self, desc: str) -> dict[str, Any] | None:
        """Steps to ``total``, logging, checking and checkpointing; the lock held throughout.

        Returns:
            None when the run ran; the saved ``run.json`` when it was already finished.

        Raises:
            ArchtoolsFailure: a non-finite loss; :class:`RunStopped` after SIGTERM.
        """
        cfg, rt = self.cfg, self.rt
        try:
            if self.finished:
                saved = json.loads((self.run_dir / RUN_NAME).read_text(encoding="utf-8"))
                return dict(saved)
            self.t0 = time.perf_counter()
            self.write_summary("running")
            bar = tqdm(
                total=self.total,
                initial=self.step,
                disable=not (rt.is_main and cfg.progress),
                desc=desc,
                dynamic_ncols=True,
                mininterval=0.5,
            )
            try:
                with _on_sigterm() as term:
                    for s in range(self.step + 1, self.total + 1):
                        self.run_step(s)
                        at_ck = s % cfg.checkpoint_every == 0 or s == self.total
                        at_log = at_ck or s % cfg.log_every == 0
                        if at_log:
                            self._flush_checked(s)
                        bar.update(1)
                        if at_log and rt.is_main:
                            bar.set_postfix(self.postfix(), refresh=False)
                        self.between(s, at_ck)
                        stop = (
                            term.requested
                            if rt.world == 1
                            else (at_log and rt.any_rank(term.requested))
                        )
                        if stop and not at_log:
                            self._flush_checked(s)
                        if at_ck or stop:
                            self.checkpoint(self.epoch_of(s))
                        if self.hooks.after_step is not None:
                            self.hooks.after_step(s)
                        if stop:
                            message = (
                                f"stopped by SIGTERM after step {s}: checkpoint written; "
                                "--resume continues"
                            )
                            self.write_summary("stopped", failure=message)
                            raise RunStopped(message)
            finally:
                bar.close()
                if rt.is_main:
                    self.close_outputs()
            return None
        finally:
            self.lock.release()

    def _flush_checked(self, s: int) -> None:
        """Check the losses kept since the last flush, write the good steps' rows."""
        bad = self.check_finite()
        if bad is None:
            self.flush(s)
            return
        step, phase, value = bad
        self.flush(step - 1)
        self.step = step - 1
        self.stop_nonfinite(step, phase, value)

    # -- what a subclass says ----------------------------------------------------------------
    def run_step(self, s: int) -> None:
        """Step ``s`` (1-based): the optimiser work; values kept on the device for :meth:`flush`."""
        raise NotImplementedError

    def flush(self, upto: int) -> None:
        """Copy the kept values of the steps up to ``upto`` off the device once, write rows."""
        raise NotImplementedError

    def postfix(self) -> dict[str, Any]:
        """The progress bar's figures, after a flush."""
        return {}

    def between(self, s: int, at_checkpoint: bool) -> None:
        """Called after each step's flush, before its checkpoint (e.g. sync checks)."""

    def build_state(self, epoch: int) -> dict[str, Any]:
        """The subclass's part of a checkpoint (models, optimisers, scalers, ...)."""
        raise NotImplementedError

    def restore_state(self, ck: dict[str, Any]) -> None:
        """Restore :meth:`build_state` from a checkpoint loaded to the CPU."""
        raise NotImplementedError

    def open_outputs(self, resume: bool) -> None:
        """Rank 0: write the config, open the logs (cut back to the checkpoint on resume)."""
        raise NotImplementedError

    def sync_outputs(self) -> None:
        """Rank 0: fsync the logs."""

    def close_outputs(self) -> None:
        """Rank 0: close the logs."""

    def summary(self, status: str, failure: str | None) -> dict[str, Any]:
        """``run.json`` beyond ``format`` and ``kind``."""
        raise NotImplementedError

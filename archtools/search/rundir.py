"""Run directories: the files a run writes, the lock held while it runs, start-over rules.

A run directory (of ``archtools search`` or ``archtools train``) is owned by one process at a
time: :class:`RunLock` holds an OS file lock (``fcntl.flock``) on ``RUN/.lock`` for the life of
the run, and writes the holder's pid and host into it; a second run on the same directory is
refused with both named. The kernel releases the lock when its process ends, however it ends,
so the lock of a killed run never blocks the next one (the file stays, its contents stale).

:func:`prepare_run_dir` applies the start rules:

- a fresh run refuses a directory that already holds a run (``--resume`` continues it,
  ``--restart`` discards it: only the files a run writes are removed);
- ``--resume`` needs ``checkpoints/last.pt``; a run killed before its first checkpoint can only
  be started over, and the message says ``--restart``;
- on resume and restart the temporary files of killed atomic writes (``.NAME.*.tmp``, up to a
  checkpoint's size) are removed.

Example:
    >>> import tempfile, pathlib
    >>> run = pathlib.Path(tempfile.mkdtemp()) / "run"
    >>> with RunLock(run) as lock:
    ...     try:
    ...         RunLock(run).acquire()
    ...     except ArchtoolsError as err:
    ...         print("refused:", "in use by pid" in str(err))
    refused: True
    >>> prepare_run_dir(run, resume=False)  # a lock file alone is no run
    'fresh'
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from pathlib import Path
from types import TracebackType
from typing import IO, Literal

from archtools.analysis.final import FINAL_SELECTION_NAME
from archtools.analysis.runinfo import FINAL_SPEC_NAME, RUN_FORMAT, RUN_NAME
from archtools.errors import ArchtoolsError
from archtools.search.checkpoint import CHECKPOINT_DIR, last_checkpoint_path
from archtools.search.config import CONFIG_NAME
from archtools.search.trace import GATES_NAME, SCALARS_NAME

__all__ = ["FINAL_SPEC_NAME", "RUN_FILES", "RUN_FORMAT", "RUN_NAME", "RunLock", "prepare_run_dir"]

LOCK_NAME = ".lock"
SPEC_NAME = "spec.json"
MODEL_NAME = "model.pt"
RUN_FILES = (
    CONFIG_NAME, GATES_NAME, SCALARS_NAME, FINAL_SPEC_NAME, FINAL_SELECTION_NAME, RUN_NAME,
    SPEC_NAME, MODEL_NAME,
)  # fmt: skip
"""Every file a search or a training run writes at the top of its directory."""

Start = Literal["fresh", "resume", "restart"]


class RunLock:
    """An exclusive OS lock on ``RUN/.lock`` (``fcntl.flock``), held until :meth:`release`.

    Args:
        run_dir: the run directory (created when missing).
    """

    def __init__(self, run_dir: str | os.PathLike[str]) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fh: IO[str] | None = None

    def acquire(self) -> RunLock:
        """Take the lock without waiting.

        Raises:
            ArchtoolsError: another live process holds it (its pid and host named).
        """
        self.run_dir.mkdir(parents=True, exist_ok=True)
        fh = self.path.open("a+", encoding="utf-8")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "unknown"
            fh.close()
            raise ArchtoolsError(
                f"in use by {holder} (another run holds {LOCK_NAME}): wait for it to end, "
                "or use another --out",
                where=str(self.run_dir),
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        fh.flush()
        self._fh = fh
        return self

    def release(self) -> None:
        """Give the lock up (closing the file releases it)."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fh is not None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.release()


def run_files(run_dir: str | os.PathLike[str]) -> list[str]:
    """The names of the run files (and ``checkpoints``) present in ``run_dir``."""
    run = Path(run_dir)
    return [n for n in (*RUN_FILES, CHECKPOINT_DIR) if (run / n).exists()]


def remove_stale_temporaries(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files of killed atomic writes (``.NAME.*.tmp``) in a run directory.

    Only call this while holding the run's lock (no live writer can own them then).

    Returns:
        The files removed.
    """
    run = Path(run_dir)
    gone = []
    for folder in (run, run / CHECKPOINT_DIR):
        if folder.is_dir():
            for p in folder.glob(".*.tmp"):
                if p.is_file():
                    p.unlink(missing_ok=True)
                    gone.append(p)
    return gone


def clear_run(run_dir: str | os.PathLike[str]) -> None:
    """Remove the files a run writes (and only those) from ``run_dir``."""
    run = Path(run_dir)
    for p in (*(run / n for n in RUN_FILES), last_checkpoint_path(run)):
        p.unlink(missing_ok=True)
    remove_stale_temporaries(run)
    ck = last_checkpoint_path(run).parent
    if ck.is_dir() and not any(ck.iterdir()):
        ck.rmdir()


def _complete(run: Path) -> bool:
    """Whether ``run.json`` says the run is complete (keep_checkpoint may have removed its
    checkpoint)."""
    try:
        summary = json.loads((run / RUN_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and summary.get("status") == "complete"


def prepare_run_dir(run_dir: str | os.PathLike[str], resume: bool, restart: bool = False) -> Start:
    """Check ``run_dir`` against the start rules (module docstring) and tidy it for the start.

    Call it holding the run's lock; with ``restart`` it removes the previous run's files.

    Returns:
        ``fresh``, ``resume`` or ``restart``.

    Raises:
        ArchtoolsError: naming the directory and the flag that would proceed.
    """
    run = Path(run_dir)
    if resume and restart:
        raise ArchtoolsError("give --resume or --restart, not both", where=str(run))
    found = run_files(run)
    if resume:
        if not last_checkpoint_path(run).is_file() and not _complete(run):
            why = (
                f"it holds {', '.join(found)} but stopped before its first checkpoint"
                if found
                else "it holds no run"
            )
            raise ArchtoolsError(
                f"nothing to resume: no {CHECKPOINT_DIR}/last.pt ({why}): pass --restart to "
                "start it over",
                where=str(run),
            )
        remove_stale_temporaries(run)
        return "resume"
    if restart:
        clear_run(run)
        return "restart"
    if found:
        if last_checkpoint_path(run).is_file():
            todo = "pass --resume to continue it, --restart to discard it, or another --out"
        else:
            todo = "it has no checkpoint: pass --restart to start it over, or another --out"
        raise ArchtoolsError(f"already holds a run ({', '.join(found)}): {todo}", where=str(run))
    return "fresh"

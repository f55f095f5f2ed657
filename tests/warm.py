"""Real child processes that start warm: forks of a server that has imported torch and the search.

A test that needs a real process (one a real signal kills, whose exit code and stderr it reads)
but not a fresh interpreter runs ``python -c CODE ARGS`` as :func:`run_code` (or
:func:`start_code`, the ``Popen`` form) instead. The child is forked from multiprocessing's fork
server, which imported torch, ``torch._dynamo`` (torch's optimizers import it on first use,
~1.3 s) and archtools' search once per test worker; so a child starts in milliseconds where an
interpreter spends ~4 s of CPU importing them. Everything else is the child's own: its process
(pid, signals, exit status as ``subprocess`` reports it: ``-N`` when killed by signal ``N``,
``1`` for an uncaught exception, ``sys.exit``'s code), its ``sys.argv`` (``["-c", *args]``),
its environment changes and its stderr (a file, read back).

The fork server holds no thread when it forks (it only imported modules), which is what makes
forking it safe; torch's thread pools start in the child.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PRELOAD = ["torch", "torch._dynamo", "archtools.search.trainer", "archtools.cli.main"]
"""What the fork server imports before it forks the first child."""

_CTX: list[Any] = []


def _context() -> Any:
    if not _CTX:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _CTX.append(ctx)
    return _CTX[0]


def _child(code: str, args: list[str], env: dict[str, str], out: str, err: str) -> None:
    """In the child: stdout and stderr to files, the environment, then ``code`` as ``-c``."""
    for fd, path in ((1, out), (2, err)):
        f = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    os.environ.update(env)
    sys.argv = ["-c", *args]
    exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})


@dataclass
class Completed:
    """What a finished child left: its exit status (``subprocess``'s convention) and output."""

    returncode: int
    stdout: str
    stderr: str


class WarmProcess:
    """A started child (``subprocess.Popen``'s ``pid``, ``poll``, ``wait``, ``returncode``)."""

    def __init__(self, code: str, args: list[str], env: dict[str, str] | None = None) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="archtools-warm-")
        self._out = str(Path(self._dir.name) / "stdout")
        self._err = str(Path(self._dir.name) / "stderr")
        self._proc = _context().Process(
            target=_child, args=(code, list(args), dict(env or {}), self._out, self._err)
        )
        self._proc.start()
        self.pid: int = int(self._proc.pid)

    @property
    def returncode(self) -> int | None:
        """Exit status once it has ended (``-N``: killed by signal ``N``), else None."""
        return self._proc.exitcode  # type: ignore[no-any-return]

    def poll(self) -> int | None:
        """The exit status if it has ended, without waiting."""
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the end; a child still running after ``timeout`` is killed and it raises."""
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            os.kill(self.pid, signal.SIGKILL)
            self._proc.join()
            raise TimeoutError(f"warm child {self.pid} ran past {timeout} s")
        return int(self._proc.exitcode)

    def result(self, timeout: float | None = None) -> Completed:
        """Wait, then the exit status and what it wrote; its files go."""
        code = self.wait(timeout)
        try:
            return Completed(code, Path(self._out).read_text(errors="replace"),
                             Path(self._err).read_text(errors="replace"))  # fmt: skip
        finally:
            self._dir.cleanup()

    def stderr_text(self) -> str:
        """What it has written to stderr so far."""
        return Path(self._err).read_text(errors="replace")


def start_code(code: str, *args: str, env: dict[str, str] | None = None) -> WarmProcess:
    """``python -c code args...`` as a warm child, started (``subprocess.Popen``'s form)."""
    return WarmProcess(code, list(args), env)


def run_code(code: str, *args: str, env: dict[str, str] | None = None,
             timeout: float | None = 900) -> Completed:  # fmt: skip
    """``python -c code args...`` as a warm child, to its end (``subprocess.run``'s form)."""
    return start_code(code, *args, env=env).result(timeout)


CLI = "import sys\nfrom archtools.cli.main import main\nmain(sys.argv[1:])\n"
"""``python -m archtools ARGS`` as :func:`run_code` / :func:`start_code` code."""

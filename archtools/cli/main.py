"""Entry point of the ``archtools`` CLI: registers the command groups and maps errors.

Known errors become one line on stderr: :class:`~archtools.errors.ArchtoolsError` (bad input)
exits 2, :class:`~archtools.errors.ArchtoolsFailure` exits 1. Set ``ARCHTOOLS_DEBUG=1`` to see
the traceback. Command modules import torch lazily, inside the commands that need it, so the
analytic commands start fast.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator

import typer

from archtools.cli.output import install_warnings
from archtools.errors import ArchtoolsError, ArchtoolsFailure

app = typer.Typer(
    name="archtools",
    help=(
        "FPG-NAS toolkit: the fpgnas-v1 search space, analytic FLOPs equal to fvcore, "
        "discrete-architecture specs, supernet search, trace analysis and pose evaluation."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register() -> None:
    # Each command module defines its commands on its own ``app`` (typer), groups as named
    # sub-apps of it; here each module's app is added, nameless, so its commands and groups
    # join the top level, in this order.
    from archtools.cli import (
        commands_analysis,
        commands_bench,
        commands_data,
        commands_demo,
        commands_eval,
        commands_flops,
        commands_latency,
        commands_memory,
        commands_search,
        commands_space,
        commands_spec,
        commands_study,
    )

    for mod in (
        commands_space,
        commands_flops,
        commands_memory,
        commands_spec,
        commands_search,
        commands_analysis,
        commands_eval,
        commands_latency,
        commands_bench,
        commands_data,
        commands_demo,
        commands_study,
    ):
        app.add_typer(mod.app)


_register()


def _fail(code: int, message: str) -> None:
    sys.stderr.write(f"archtools: error: {message}\n")
    raise SystemExit(code)


BROKEN_PIPE_EXIT = 128 + 13
"""Exit status when the reader of stdout went away (``archtools sample | head -1``): that of a
process ended by SIGPIPE, as the shell reports it."""
_INPUT_OS_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, FileExistsError,
                    PermissionError)


def _os_message(exc: OSError) -> str:
    """An OS error as one line naming its file, without Python's class name."""
    why = exc.strerror or str(exc)
    return f"{exc.filename}: {why}" if exc.filename is not None else why


def _quiet_broken_pipe() -> None:
    # stdout's reader is gone: point it at /dev/null so that the interpreter's last flush at
    # exit does not print "Exception ignored ... BrokenPipeError", and end as SIGPIPE would
    with contextlib.suppress(OSError, ValueError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    raise SystemExit(BROKEN_PIPE_EXIT)


def _pipe_broke() -> bool:
    """Whether click ended the command on a broken stdout: it swaps in its flush wrapper
    (``PacifyFlushWrapper``, in click or in the copy typer bundles) and exits 1."""
    return type(sys.stdout).__name__.lstrip("_") == "PacifyFlushWrapper"


@contextlib.contextmanager
def _plain_help_off_a_terminal() -> Iterator[None]:
    """Off a terminal (a pipe, a file, a CI log) ``--help`` is click's plain text, wrapped at 80
    columns: rich's boxed option tables cut long words there (``torch-train-corre…``).
    ``TYPER_USE_RICH`` set in the environment decides instead."""
    import typer.core

    before = typer.core.HAS_RICH
    if os.environ.get("TYPER_USE_RICH") is None and not sys.stdout.isatty():
        typer.core.HAS_RICH = False
    try:
        yield
    finally:
        typer.core.HAS_RICH = before


def main(argv: list[str] | None = None) -> None:
    """Run the CLI (console script ``archtools`` and ``python -m archtools``).

    Errors end as one line (``archtools: error: ...``): bad input exits 2, a failure 1; a
    broken stdout pipe ends quietly (exit 141); warnings print as one ``warning:`` line each.
    ``--help`` off a terminal is plain text at 80 columns.
    """
    debug = os.environ.get("ARCHTOOLS_DEBUG") == "1"
    if not debug:
        install_warnings()
    try:
        with _plain_help_off_a_terminal():
            app(args=argv, standalone_mode=True)
    except (ArchtoolsError, ArchtoolsFailure) as exc:
        if debug:
            raise
        _fail(exc.exit_code, str(exc))
    except KeyboardInterrupt:
        _fail(130, "interrupted")
    except SystemExit:
        if _pipe_broke():
            _quiet_broken_pipe()
        raise
    except BrokenPipeError:
        _quiet_broken_pipe()
    except OSError as exc:
        if debug:
            raise
        _fail(2 if isinstance(exc, _INPUT_OS_ERRORS) else 1, _os_message(exc))
    except RecursionError:
        if debug:
            raise
        _fail(1, "input nested too deeply to process (set ARCHTOOLS_DEBUG=1 for the traceback)")
    except Exception as exc:  # an unexpected bug: one line unless debugging
        if debug:
            raise
        _fail(1, f"internal error: {exc} (set ARCHTOOLS_DEBUG=1 for the traceback)")

"""Entry point of the ``archtools`` CLI: registers the command groups and maps errors.

Known errors become one line on stderr: :class:`~archtools.errors.ArchtoolsError` (bad input)
exits 2, :class:`~archtools.errors.ArchtoolsFailure` exits 1. Set ``ARCHTOOLS_DEBUG=1`` to see
the traceback. Command modules import torch lazily, inside the commands that need it, so the
analytic commands start fast.
"""

from __future__ import annotations

import os
import sys

import typer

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
    # Each group module defines its commands in a ``register(app)`` function, called here
    # explicitly, so there is no registration as an import side effect.
    from archtools.cli import (
        commands_analysis,
        commands_bench,
        commands_budget,
        commands_demo,
        commands_eval,
        commands_flops,
        commands_memory,
        commands_search,
        commands_space,
        commands_spec,
    )

    for mod in (
        commands_space,
        commands_budget,
        commands_flops,
        commands_memory,
        commands_spec,
        commands_search,
        commands_analysis,
        commands_eval,
        commands_bench,
        commands_demo,
    ):
        mod.register(app)


_register()


def _fail(code: int, message: str) -> None:
    sys.stderr.write(f"archtools: error: {message}\n")
    raise SystemExit(code)


def main(argv: list[str] | None = None) -> None:
    """Run the CLI (console script ``archtools`` and ``python -m archtools``)."""
    debug = os.environ.get("ARCHTOOLS_DEBUG") == "1"
    try:
        app(args=argv, standalone_mode=True)
    except (ArchtoolsError, ArchtoolsFailure) as exc:
        if debug:
            raise
        _fail(exc.exit_code, str(exc))
    except KeyboardInterrupt:
        _fail(130, "interrupted")
    except SystemExit:
        raise
    except Exception as exc:  # an unexpected bug: one line unless debugging
        if debug:
            raise
        _fail(1, f"{type(exc).__name__}: {exc} (set ARCHTOOLS_DEBUG=1 for the traceback)")

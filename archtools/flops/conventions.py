"""FLOPs conventions: named rules that turn an :class:`~archtools.flops.ops.Op` into FLOPs.

The dialects themselves (fvcore, the default; torch, thop, ptflops, deepspeed, calflops,
torchinfo, macs, ...) are defined in :mod:`archtools.flops.dialects`; this module is the
registry every count goes through. Every result carries the name of the convention it was
computed under; conventions are never mixed silently. ``fma2`` is kept as an alias of
``torch``.

Example:
    >>> from archtools.flops.ops import conv2d
    >>> op = conv2d("c", 4, 8, 1, (2, 2))
    >>> get_convention("fvcore").flops(op), get_convention("fma2").flops(op)
    (128, 256)
    >>> get_convention("fma2").name, get_convention("fma2").alias_of
    ('fma2', 'torch')
"""

from __future__ import annotations

from dataclasses import replace

from archtools.errors import unknown_name
from archtools.flops.dialects import ALIASES, DIALECTS, Convention, KnownBug, Rule

CONVENTIONS: dict[str, Convention] = dict(DIALECTS)
"""Every convention by name (aliases not included: see :data:`ALIASES`)."""

DEFAULT_CONVENTION = "fvcore"

GFLOP = 10**9
"""FLOPs in one GFLOP (SPEC section 5: "GFLOPs" = 1e9 of the convention's FLOPs)."""

_ALIASED = {a: replace(CONVENTIONS[t], name=a, alias_of=t) for a, t in ALIASES.items()}


def convention_names() -> list[str]:
    """Every accepted name: the conventions, then the aliases."""
    return [*CONVENTIONS, *ALIASES]


def get_convention(name: str | Convention) -> Convention:
    """Look a convention up by name or alias (a Convention is returned as is)."""
    if isinstance(name, Convention):
        return name
    if name in CONVENTIONS:
        return CONVENTIONS[name]
    if name in _ALIASED:
        return _ALIASED[name]
    raise unknown_name("convention", name, convention_names())


__all__ = [
    "ALIASES",
    "CONVENTIONS",
    "DEFAULT_CONVENTION",
    "GFLOP",
    "Convention",
    "KnownBug",
    "Rule",
    "convention_names",
    "get_convention",
]

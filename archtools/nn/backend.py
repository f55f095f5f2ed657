"""Which supernet implementation a run uses: one function, from device, dtype and config.

:func:`choose_impl` returns an :class:`ImplChoice` (``naive`` or ``fused``, whether the
native CPU kernels run, their instruction set, and why); the training loop passes it to
:class:`~archtools.nn.supernet.Supernet` and records ``choice.as_dict()`` in ``run.json``.
``auto`` picks the fused implementation only where it was measured faster than the naive
one (:data:`MEASURED`, the one table of those figures; ``reports/bench-supernet.md`` holds
the runs). Both compute the same function: equal within float32 rounding
(``tests/test_fast_supernet.py``).

Example:
    >>> avx2 = frozenset({"avx2"})
    >>> c = choose_impl("cpu", cpu_features=avx2, native_available=True)
    >>> c.impl, c.native, c.isa
    ('fused', True, 'avx2')
    >>> choose_impl("cuda").impl
    'naive'
    >>> choose_impl("cpu", requested="fast", native_available=False).as_dict()["impl"]
    'fused'
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch

from archtools.errors import ArchtoolsError
from archtools.nn.fused.kernels import build

IMPLS: tuple[str, ...] = ("auto", "naive", "fused")
"""Values of the ``impl`` setting."""
ALIASES: dict[str, str] = {"fast": "fused"}
"""Older names still accepted (``impl: fast`` in configs written before ``fused``)."""
MEASURED_ACTIVATIONS = "lean"
"""The ``activations`` mode every figure of :data:`MEASURED` was taken with."""


@dataclass(frozen=True)
class Measurement:
    """One measured speedup of the fused supernet over the naive one (CPU, float32).

    Attributes:
        cpu: the CPU's vector feature set: ``avx512`` (AVX-512F) or ``avx2`` (AVX2, no
            AVX-512).
        native: whether the native kernels ran (the native build's feature set is ``cpu``).
        speedup: naive step time over fused step time (the lowest of the runs).
        figure: the figure as reported.
        command: what was timed.
        where: the CPU and the record.
    """

    cpu: str
    native: bool
    speedup: float
    figure: str
    command: str
    where: str


MEASURED: tuple[Measurement, ...] = (
    Measurement("avx512", True, 3.01, "3.01-3.60x (median 3.43, seven runs)",
                "archtools bench supernet --resolution 128x128 --batch-size 8",
                "AVX-512 CPU, 2 cores; reports/bench-supernet.md"),
    Measurement("avx2", True, 1.22, "1.22x (twice: naive 9.65 s, fused 7.89 s per step)",
                "archtools bench supernet --resolution 128x128 --batch-size 8",
                "AMD EPYC, AVX2, no AVX-512, 2 cores; issue 15, reports/bench-supernet.md"),
    Measurement("avx2", True, 1.75, "1.75x (44.5 s naive, 25.5 s fused)",
                "archtools search --resolution 64x64 --steps 5",
                "AMD EPYC, AVX2, no AVX-512, 2 cores; issue 15, reports/bench-supernet.md"),
    Measurement("avx2", False, 1.16, "1.16x and 11.6x per step pair, wall (medians 2.2x)",
                "weight steps, 64x64, batch 2, 19 candidates, ARCHTOOLS_NATIVE=0, 2 threads",
                "AMD EPYC, AVX2, no AVX-512; one pair under load 13-18 from other work on "
                "the 2 cores; reports/bench-supernet.md"),
)  # fmt: skip
"""Every measurement the rule of :func:`choose_impl` rests on (CPU only: the fused path has
never been measured faster on a GPU). The runs are in ``reports/bench-supernet.md``."""


def feature_set(features: frozenset[str]) -> str:
    """``avx512``, ``avx2`` or ``generic``: the vector features :data:`MEASURED` tells apart.

    Example:
        >>> feature_set(frozenset({"avx2", "avx512f"})), feature_set(frozenset({"sse2"}))
        ('avx512', 'generic')
    """
    if "avx512f" in features:
        return "avx512"
    return "avx2" if "avx2" in features else "generic"


def measured_faster(cpu: str, native: bool) -> Measurement | None:
    """The slowest measurement of fused against naive on ``cpu`` (with or without the native
    kernels), when every one of them was faster; None when none was, or none was taken."""
    rows = [m for m in MEASURED if m.cpu == cpu and m.native == native]
    if not rows or min(m.speedup for m in rows) <= 1.0:
        return None
    return min(rows, key=lambda m: m.speedup)


@dataclass(frozen=True)
class ImplChoice:
    """The implementation a run uses, and why.

    Attributes:
        impl: ``naive`` or ``fused``.
        native: whether the fused layers may run the native CPU kernels.
        isa: the native build's instruction set (``avx512``, ``avx2``, ``generic``), or None
            without native kernels.
        reason: one line: the rule or request that decided, with its measurement.
        requested: the ``impl`` setting (``auto``, ``naive`` or ``fused``).
        device: the device type it was chosen for.
    """

    impl: str
    native: bool
    isa: str | None
    reason: str
    requested: str
    device: str

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (for ``run.json``)."""
        return asdict(self)


def normalize_impl(requested: str) -> str:
    """``requested`` as one of :data:`IMPLS` (aliases resolved).

    Raises:
        ArchtoolsError: an unknown name.
    """
    name = ALIASES.get(str(requested), str(requested))
    if name not in IMPLS:
        valid = ", ".join([*IMPLS, *ALIASES])
        raise ArchtoolsError(f"impl must be one of {valid}, got {requested!r}")
    return name


def _native_available() -> bool:
    from archtools.nn.fused import kernels

    return kernels.available()


def choose_impl(
    device: torch.device | str,
    dtype: torch.dtype = torch.float32,
    requested: str = "auto",
    activations: str = MEASURED_ACTIVATIONS,
    cpu_features: frozenset[str] | None = None,
    native_available: bool | None = None,
) -> ImplChoice:
    """Decide the supernet implementation (naive, fused, or fused with native kernels).

    The rule of ``auto``, from :data:`MEASURED`: on a GPU (any device but the CPU), naive;
    on the CPU, fused where the fused path was measured faster than naive for this CPU's
    feature set (with the native kernels where they can run: float32 and a C compiler;
    without them otherwise), with ``activations: lean`` (the mode measured) and float32;
    naive everywhere else. Measured: AVX-512 CPU with native kernels 3.0-3.6x at 128x128
    batch 8; AMD EPYC with AVX2 and no AVX-512, native kernels: 1.22x at 128x128 batch 8
    (bench) and 1.75x in ``archtools search --resolution 64x64 --steps 5``; the same EPYC
    without native kernels (``ARCHTOOLS_NATIVE=0``), weight steps at 64x64 batch 2: 1.16x
    and 11.6x in the two step pairs of one paced pair of processes (wall; naive 373 and 321
    s, fused 32 and 277 s per step, the machine under a load of 13-18 from other work: a
    noisy figure, but every step faster). AVX-512 without native kernels, and CPUs with
    neither AVX2 nor AVX-512, were never measured: naive.

    ``naive`` and ``fused`` (alias ``fast``) are taken as requested; a fused choice still
    runs native kernels only where they can.

    Args:
        device: the device the supernet runs on.
        dtype: its parameters' dtype (the native kernels take float32 only).
        requested: ``auto``, ``naive``, ``fused`` (or ``fast``).
        activations: the fused layers' ``activations`` mode.
        cpu_features: the CPU's feature flags (default: this CPU's, ``/proc/cpuinfo``).
        native_available: whether the native kernels can run here (default: they are
            compiled and loaded, :func:`archtools.nn.fused.kernels.available`; asked only
            when needed).

    Returns:
        The :class:`ImplChoice`.

    Raises:
        ArchtoolsError: an unknown ``requested``.
    """
    req = normalize_impl(requested)
    kind = torch.device(device).type
    feats = build.cpu_features() if cpu_features is None else cpu_features
    native = False
    why_not = ""
    if kind != "cpu":
        why_not = f"native kernels are CPU code (device {kind})"
    elif dtype != torch.float32:
        why_not = f"native kernels take float32 (dtype {dtype})"
    elif req != "naive":
        native = _native_available() if native_available is None else bool(native_available)
        why_not = "" if native else "native kernels not available (disabled or no compiler)"
    isa = build.resolve_isa(build.isa_setting(), feats) if native else None

    def made(impl: str, reason: str) -> ImplChoice:
        on = native and impl == "fused"
        return ImplChoice(impl, on, isa if on else None, reason, req, kind)

    if req == "naive":
        return made("naive", "requested")
    if req == "fused":
        return made("fused", "requested" + (f"; {why_not}" if why_not else ""))
    if kind != "cpu":
        return made("naive", f"auto: on {kind} the fused path has never been measured faster")
    if dtype != torch.float32:
        return made("naive", f"auto: the fused path was measured in float32 only, not {dtype}")
    if activations != MEASURED_ACTIVATIONS:
        return made("naive", f"auto: fused measured with activations={MEASURED_ACTIVATIONS} only")
    cpu = isa if native and isa is not None else feature_set(feats)
    hit = measured_faster(cpu, native)
    kernels_ = "native kernels" if native else "no native kernels"
    if hit is None:
        return made(
            "naive", f"auto: fused not measured faster on a {cpu} CPU with {kernels_}"
        )
    return made("fused", f"auto: fused measured {hit.figure} on a {cpu} CPU with {kernels_}")

"""Which supernet implementation a run uses: one function, from device, dtype and config.

:func:`choose_impl` returns an :class:`ImplChoice` (``naive`` or ``fused``, whether the
native CPU kernels run, their instruction set, and why); the training loop passes it to
:class:`~archtools.nn.supernet.Supernet` and records ``choice.as_dict()`` in ``run.json``.
``auto`` picks the fused implementation only where it was measured faster than the naive
one, for the CPU's vector features, the input size and the autocast (:data:`MEASURED`,
the one table of those figures; the reports it names hold the runs). Both compute the same
function: equal within float32 rounding (``tests/test_fast_supernet.py``).

Example:
    >>> avx2 = frozenset({"avx2"})
    >>> c = choose_impl("cpu", cpu_features=avx2, native_available=True, size=(64, 64))
    >>> c.impl, c.native, c.isa
    ('fused', True, 'avx2')
    >>> choose_impl("cpu", cpu_features=avx2, native_available=True, size=(128, 128)).impl
    'naive'
    >>> choose_impl("cuda").impl
    'naive'
    >>> choose_impl("cpu", requested="fast", native_available=False).as_dict()["impl"]
    'fused'
"""

from __future__ import annotations

import math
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
    """One measured speedup of the fused supernet over the naive one (CPU, float32 weights).

    Attributes:
        cpu: the CPU's vector feature set: ``avx512`` (AVX-512F) or ``avx2`` (AVX2, no
            AVX-512).
        native: whether the native kernels ran (the native build's feature set is ``cpu``).
        size: the input side timed (square inputs, ``size`` x ``size``).
        speedup: naive step time over fused step time (for repeated runs, the lowest).
        figure: the figure as reported.
        command: what was timed.
        where: the CPU and the record (a file under ``reports/``).
        amp: the autocast of the timed steps (``off`` or ``bf16``).
    """

    cpu: str
    native: bool
    size: int
    speedup: float
    figure: str
    command: str
    where: str
    amp: str = "off"


WHOLE_STEP = "archtools bench search --part impl (the whole search step, batch 8)"
EPYC = "AMD EPYC, AVX2, no AVX-512, 2 cores, L2 512 KiB; "

MEASURED: tuple[Measurement, ...] = (
    Measurement("avx512", True, 128, 3.01, "3.01-3.60x (median 3.43, seven runs)",
                "archtools bench supernet --resolution 128x128 --batch-size 8",
                "AVX-512 CPU, 2 cores; reports/bench-supernet.md"),
    Measurement("avx2", True, 128, 1.13, "1.13-1.22x (weights step only, three runs)",
                "archtools bench supernet --resolution 128x128 --batch-size 8",
                "AMD EPYC, AVX2, no AVX-512, 2 cores; issue 15 (1.22x twice), "
                "reports/bench-supernet.md; 1.13x: reports/bench-supernet-avx2.md"),
    Measurement("avx2", True, 64, 1.75, "1.75x (44.5 s naive, 25.5 s fused)",
                "archtools search --resolution 64x64 --steps 5",
                "AMD EPYC, AVX2, no AVX-512, 2 cores; issue 15, reports/bench-supernet.md"),
    # the whole search step of `archtools search` (weights + architecture step), batch 8,
    # 2 threads: `archtools bench search --part impl`, three runs per size (two in
    # reports/bench-impl.md, one in reports/bench-impl-runs/); the lowest ratio is the speedup
    *(Measurement("avx2", True, size, low, figure, WHOLE_STEP, EPYC + reports)
      for size, low, figure, reports in (
        (64, 1.62, "1.62-1.83x (three runs)",
         "reports/bench-impl.md, reports/bench-impl-runs/run-a.md"),
        (96, 1.07, "1.07-1.19x (three runs)",
         "reports/bench-impl.md, reports/bench-impl-runs/run-a.md"),
        (112, 0.97, "0.97-1.08x (three runs: not reliably faster)",
         "reports/bench-impl.md, reports/bench-impl-runs/run-b.md"),
        (128, 0.86, "0.86-0.98x (three runs: fused slower)",
         "reports/bench-impl.md, reports/bench-impl-runs/run-a.md"),
        (192, 0.69, "0.69-0.79x (three runs: fused slower)",
         "reports/bench-impl.md, reports/bench-impl-runs/run-b.md"),
    )),
    *(Measurement("avx2", True, size, x, f"{x:.2f}x (one step each)", WHOLE_STEP,
                  EPYC + "reports/bench-search.md", amp="bf16")
      for size, x in ((64, 8.98), (128, 5.00))),
    # without the native kernels (ARCHTOOLS_NATIVE=0): two runs per size, one in
    # reports/bench-impl-nonative.md, one in reports/bench-impl-runs/run-c.md. (An earlier
    # figure, weight steps only at 64x64 batch 2 under a load of 13-18: 1.16x, is superseded;
    # it stays in reports/bench-supernet.md.)
    *(Measurement("avx2", False, size, low, figure, WHOLE_STEP,
                  EPYC + "reports/bench-impl-nonative.md, reports/bench-impl-runs/run-c.md")
      for size, low, figure in ((64, 0.77, "0.77-0.91x (two runs: fused slower)"),
                                (128, 0.72, "0.72-0.83x (two runs: fused slower)"))),
)  # fmt: skip
"""Every measurement the rule of :func:`choose_impl` rests on (CPU only: the fused path has
never been measured faster on a GPU). The runs are in the reports each row names."""


def feature_set(features: frozenset[str]) -> str:
    """``avx512``, ``avx2`` or ``generic``: the vector features :data:`MEASURED` tells apart.

    Example:
        >>> feature_set(frozenset({"avx2", "avx512f"})), feature_set(frozenset({"sse2"}))
        ('avx512', 'generic')
    """
    if "avx512f" in features:
        return "avx512"
    return "avx2" if "avx2" in features else "generic"


def _side(size: tuple[int, int] | int) -> float:
    """The side of the square input with as many pixels as ``size`` (height, width)."""
    if isinstance(size, int):
        return float(size)
    return math.sqrt(size[0] * size[1])


def _px(side: float) -> str:
    return f"{side:g}x{side:g}" if side == int(side) else f"{side:.0f}x{side:.0f} (pixels)"


@dataclass(frozen=True)
class Verdict:
    """What :data:`MEASURED` says of one case: fused or not, with the measurement that decided.

    Attributes:
        fused: whether fused was measured faster for the case.
        basis: the deciding measurement (a faster one, or the slower one), or None when no
            measurement covers the case.
        why: one line saying so.
    """

    fused: bool
    basis: Measurement | None
    why: str


def measured_verdict(
    cpu: str, native: bool, size: tuple[int, int] | int | None = None, amp: str = "off"
) -> Verdict:
    """Whether the fused path was measured faster than naive for one case.

    The measurements taken on ``cpu`` (``avx512``, ``avx2``), with or without the native
    kernels, under ``amp``, decide. For an input ``size`` (height, width, or a side; compared
    by pixel count): fused when every measurement at the nearest measured size at or above
    it was faster, and none at that size or smaller was slower or equal. Speedups fall with
    the input size on the CPUs measured (1.6x at 64x64, 0.9x at 128x128 on an AVX2 EPYC), so
    a size above a slower one, or larger than every measurement, is naive. Without a size:
    fused only when every measurement was faster.

    Example:
        >>> measured_verdict("avx2", True, (64, 64)).fused
        True
        >>> v = measured_verdict("avx2", True, (128, 128))
        >>> v.fused, v.basis.speedup < 1
        (False, True)
        >>> measured_verdict("avx512", True, (512, 512)).why
        'fused not measured at 512x512 or larger (measured up to 128x128)'
    """
    rows = [m for m in MEASURED if m.cpu == cpu and m.native == native and m.amp == amp]
    if not rows:
        return Verdict(False, None, "fused not measured")
    if size is None:
        m = min(rows, key=lambda m: m.speedup)
        return Verdict(m.speedup > 1.0, m, f"fused measured {m.figure} at {_px(m.size)}")
    side = _side(size)
    slower = [m for m in rows if m.size <= side and m.speedup <= 1.0]
    if slower:
        m = max(slower, key=lambda m: (m.size, -m.speedup))
        return Verdict(False, m, f"fused measured {m.figure} at {_px(m.size)}")
    above = [m for m in rows if m.size >= side]
    if not above:
        top = max(m.size for m in rows)
        return Verdict(False, None, f"fused not measured at {_px(side)} or larger "
                                    f"(measured up to {_px(top)})")  # fmt: skip
    nearest = min(m.size for m in above)
    m = min((m for m in above if m.size == nearest), key=lambda m: m.speedup)
    return Verdict(m.speedup > 1.0, m, f"fused measured {m.figure} at {_px(m.size)}")


def measured_faster(
    cpu: str, native: bool, size: tuple[int, int] | int | None = None, amp: str = "off"
) -> Measurement | None:
    """The measurement that makes fused the choice for the case, or None
    (:func:`measured_verdict`)."""
    v = measured_verdict(cpu, native, size, amp)
    return v.basis if v.fused else None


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
    size: tuple[int, int] | None = None,
    amp: str = "off",
) -> ImplChoice:
    """Decide the supernet implementation (naive, fused, or fused with native kernels).

    The rule of ``auto``, from :data:`MEASURED` (:func:`measured_verdict`): on a GPU (any
    device but the CPU), naive; on the CPU, fused where the fused path was measured faster
    than naive for this CPU's feature set (with the native kernels where they can run:
    float32 and a C compiler; without them otherwise), under the run's autocast (``amp``),
    at the run's input ``size``, as :func:`measured_verdict` reads the table. Naive
    everywhere else: any other dtype than float32, another ``activations`` mode than
    ``lean`` (the mode measured), CPUs with neither AVX2 nor AVX-512, and sizes or autocast
    modes not measured. The figures, all at batch 8 unless the row says otherwise, are in
    the table and the reports it names; on the AMD EPYC with AVX2 this round measured, the
    whole search step was faster fused at 64x64 and 96x96 and not at 112x112 and above, so
    ``auto`` picks naive from 112x112 in float32 (and fused under bf16 up to 128x128, where
    naive is 5-9x slower).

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
        size: the run's input (height, width); None: unknown, and fused only where it was
            measured faster at every size.
        amp: the run's autocast, ``off``, ``bf16`` or ``fp16`` (the parameters stay float32
            under autocast: ``dtype`` is theirs).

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
    verdict = measured_verdict(cpu, native, size, amp)
    where = f"CPU {cpu}, {'native kernels' if native else 'no native kernels'}, amp {amp}"
    return made("fused" if verdict.fused else "naive", f"auto: {verdict.why} ({where})")

"""Which supernet implementation a run uses: measured on the spot, and remembered.

:func:`choose_impl` returns an :class:`ImplChoice` (``naive`` or ``fused``, whether the
native CPU kernels run, their instruction set, and why); the training loop passes it to
:class:`~archtools.nn.supernet.Supernet` and records ``choice.as_dict()`` in ``run.json``.
Both implementations compute the same function: equal within float32 rounding
(``tests/test_fast_supernet.py``). Which is faster depends on the CPU, its caches, the input
size, the batch, the candidates and the autocast (on one AVX2 EPYC the whole search step was
1.6-1.8x faster fused at 64x64 and 0.86-0.98x at 128x128: ``reports/bench-impl.md``), so
``auto`` does not read a table: a search times a few steps of each at its own shape before
its first step (:mod:`archtools.search.implprobe`) and hands the figures here as a
:class:`Probe`; the faster one is used. The verdict is cached, as cuDNN's benchmark mode,
Triton's autotuner and FFTW's wisdom do, in ``$ARCHTOOLS_CACHE_DIR/impl`` (default
``~/.cache/archtools/impl``, beside the native kernels' builds), one small JSON file per
machine fingerprint (:func:`machine_fingerprint`: CPU model and features, torch threads,
torch version, native build) and run shape; ``archtools bench search --part impl`` writes the
same files (:func:`write_cached`).

Example:
    >>> p = Probe(naive_s=(2.0, 2.2), fused_s=(1.1, 1.3), source="probe", cached=False)
    >>> c = choose_impl("cpu", native_available=True, probe=p, cpu_features=frozenset({"avx2"}))
    >>> c.impl, c.native, c.isa, round(p.speedup, 2)
    ('fused', True, 'avx2', 1.75)
    >>> choose_impl("cpu").impl  # nothing measured: naive
    'naive'
    >>> choose_impl("cuda").impl
    'naive'
    >>> choose_impl("cpu", requested="fast", native_available=False).as_dict()["impl"]
    'fused'
"""

from __future__ import annotations

import hashlib
import json
import statistics
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text, loads_json, read_text_file
from archtools.nn.fused.kernels import build

IMPLS: tuple[str, ...] = ("auto", "naive", "fused")
"""Values of the ``impl`` setting."""
ALIASES: dict[str, str] = {"fast": "fused"}
"""Older names still accepted (``impl: fast`` in configs written before ``fused``)."""
PROBE_WARMUP = 1
"""Untimed steps of each implementation before the timed ones (first-call costs)."""
PROBE_STEPS = 2
"""Timed weight + architecture steps of each implementation."""
CACHE_FORMAT = "archtools.impl-verdict/1"
"""The ``format`` of a cached verdict."""
CACHE_MAX_BYTES = 1 << 16
"""Largest cached verdict read (a verdict is about 1 KiB)."""


def feature_set(features: frozenset[str]) -> str:
    """``avx512``, ``avx2`` or ``generic``: the vector features the native builds tell apart.

    Example:
        >>> feature_set(frozenset({"avx2", "avx512f"})), feature_set(frozenset({"sse2"}))
        ('avx512', 'generic')
    """
    if "avx512f" in features:
        return "avx512"
    return "avx2" if "avx2" in features else "generic"


@dataclass(frozen=True)
class Probe:
    """Timed search steps of both implementations at one run's shape (seconds each).

    Attributes:
        naive_s: the timed steps of the naive implementation (empty where it failed).
        fused_s: the timed steps of the fused one (empty where it failed).
        source: ``probe`` (a search timed them at its start) or ``bench``
            (``archtools bench search --part impl``).
        cached: whether this run read them from the cache instead of timing them.
        cache_file: the cached verdict's file (None where it could not be written).
        probe_s: wall seconds this run spent timing (0 when read from the cache).
        warmup: untimed warm-up steps of each implementation before the timed ones.
        errors: an implementation's failure (``{"fused": "RuntimeError: ..."}``).
        naive_warmup_s: the naive warm-up steps (timed for the record; not cached).
        fused_warmup_s: the fused ones.
    """

    naive_s: tuple[float, ...]
    fused_s: tuple[float, ...]
    source: str = "probe"
    cached: bool = False
    cache_file: str | None = None
    probe_s: float = 0.0
    warmup: int = PROBE_WARMUP
    errors: dict[str, str] = field(default_factory=dict)
    naive_warmup_s: tuple[float, ...] = ()
    fused_warmup_s: tuple[float, ...] = ()

    def step_s(self, impl: str) -> float | None:
        """The median timed step of ``impl`` (None where it has none)."""
        steps = self.naive_s if impl == "naive" else self.fused_s
        return statistics.median(steps) if steps else None

    @property
    def faster(self) -> str:
        """``fused`` where its median step is shorter than naive's, else ``naive``."""
        naive, fused = self.step_s("naive"), self.step_s("fused")
        if fused is None:
            return "naive"
        return "fused" if naive is None or fused < naive else "naive"

    @property
    def speedup(self) -> float | None:
        """Naive's median step over fused's (above 1: fused faster); None without both."""
        naive, fused = self.step_s("naive"), self.step_s("fused")
        return naive / fused if naive and fused else None

    def as_dict(self) -> dict[str, Any]:
        """The figures as a JSON-ready dict (``run.json``'s ``impl.probe``)."""
        d = asdict(self)
        for k in ("naive_s", "fused_s", "naive_warmup_s", "fused_warmup_s"):
            d[k] = list(d[k])
        d["speedup"] = None if self.speedup is None else round(self.speedup, 4)
        return d

    def line(self) -> str:
        """One line: both median steps and where they come from."""
        parts = []
        for impl in ("naive", "fused"):
            t = self.step_s(impl)
            parts.append(f"{impl} {t:.3g} s/step" if t is not None else f"{impl} failed")
        steps = f"{len(self.naive_s)} + {len(self.fused_s)} timed steps"
        if self.cached:
            origin = f"cached ({self.source}, {steps})"
        else:
            origin = f"timed now ({steps}, {self.probe_s:.1f} s in all)"
        return f"{', '.join(parts)} at this run's shape, {origin}"


@dataclass(frozen=True)
class ImplChoice:
    """The implementation a run uses, and why.

    Attributes:
        impl: ``naive`` or ``fused``.
        native: whether the fused layers may run the native CPU kernels.
        isa: the native build's instruction set (``avx512``, ``avx2``, ``generic``), or None
            without native kernels.
        reason: one line: the measurement or request that decided.
        requested: the ``impl`` setting (``auto``, ``naive`` or ``fused``).
        device: the device type it was chosen for.
        probe: the timed steps ``auto`` decided by (:meth:`Probe.as_dict`), or None.
    """

    impl: str
    native: bool
    isa: str | None
    reason: str
    requested: str
    device: str
    probe: dict[str, Any] | None = None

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


def native_can_run(device: torch.device | str, dtype: torch.dtype = torch.float32) -> str:
    """'' where the fused layers would run the native kernels, else why not.

    Compiles (or loads) the kernels when needed.
    """
    kind = torch.device(device).type
    if kind != "cpu":
        return f"native kernels are CPU code (device {kind})"
    if dtype != torch.float32:
        return f"native kernels take float32 (dtype {dtype})"
    if not _native_available():
        return "native kernels not available (disabled or no compiler)"
    return ""


def choose_impl(
    device: torch.device | str,
    dtype: torch.dtype = torch.float32,
    requested: str = "auto",
    activations: str = "lean",
    cpu_features: frozenset[str] | None = None,
    native_available: bool | None = None,
    probe: Probe | None = None,
) -> ImplChoice:
    """Decide the supernet implementation (naive, fused, or fused with native kernels).

    ``naive`` and ``fused`` (alias ``fast``) are taken as requested; a fused choice runs the
    native kernels where they can (the CPU, float32, a C compiler). ``auto``: on the CPU, in
    float32, the faster of the two in ``probe`` (steps timed at the run's own shape:
    :mod:`archtools.search.implprobe`); naive where nothing was measured (no ``probe``), on a
    GPU (the fused path's native kernels are CPU code, and it was never measured faster
    there) and for other parameter dtypes.

    Args:
        device: the device the supernet runs on.
        dtype: its parameters' dtype (the native kernels take float32 only).
        requested: ``auto``, ``naive``, ``fused`` (or ``fast``).
        activations: the fused layers' ``activations`` mode (recorded in the reason).
        cpu_features: the CPU's feature flags (default: this CPU's, ``/proc/cpuinfo``).
        native_available: whether the native kernels can run here (default: they are
            compiled and loaded, :func:`archtools.nn.fused.kernels.available`; asked only
            when needed).
        probe: the timed steps of both implementations at the run's shape.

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

    def made(impl: str, reason: str, figures: dict[str, Any] | None = None) -> ImplChoice:
        on = native and impl == "fused"
        return ImplChoice(impl, on, isa if on else None, reason, req, kind, figures)

    if req == "naive":
        return made("naive", "requested")
    if req == "fused":
        return made("fused", "requested" + (f"; {why_not}" if why_not else ""))
    if kind != "cpu":
        return made("naive", f"auto: on {kind} naive (the fused path is not measured there)")
    if dtype != torch.float32:
        return made("naive", f"auto: naive for {dtype} parameters (the fused path is measured "
                             "in float32)")  # fmt: skip
    if probe is None:
        return made("naive", "auto: nothing measured, naive (a search times both at its start)")
    kernels = "fused with native kernels" if native else "fused without native kernels"
    errs = "".join(f"; {k} failed: {v}" for k, v in probe.errors.items())
    why = f"auto: {probe.line()} ({kernels}, activations {activations}){errs}"
    return made(probe.faster, why, probe.as_dict())


# -- the cache of verdicts ---------------------------------------------------------------------
def cache_dir() -> Path:
    """Where verdicts are kept: ``$ARCHTOOLS_CACHE_DIR/impl`` (default ``~/.cache/archtools``).

    The same base directory as the native kernels' builds
    (:func:`archtools.nn.fused.kernels.build.cache_dir`).
    """
    return build.cache_dir().parent / "impl"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def machine_fingerprint(threads: int | None = None) -> dict[str, Any]:
    """What a verdict holds for: CPU model and features, threads, torch, the native build.

    Args:
        threads: the torch threads of the timed steps (default: ``torch.get_num_threads()``).

    Example:
        >>> sorted(machine_fingerprint(2))
        ['cpu', 'features', 'native', 'threads', 'torch']
    """
    from archtools.nn.fused.kernels import _lib

    if _lib.disabled():
        native = "off (ARCHTOOLS_NATIVE=0)"
    elif _native_available() and _lib.loaded_build() is not None:
        loaded = _lib.loaded_build()
        assert loaded is not None
        native = loaded.path.name
    else:
        native = "unavailable"
    flags = build.cpu_flags_line()
    return {
        "cpu": _cpu_model(),
        "features": hashlib.sha256(flags.encode()).hexdigest()[:16],
        "threads": int(torch.get_num_threads() if threads is None else threads),
        "torch": torch.__version__,
        "native": native,
    }


def cache_key(fingerprint: dict[str, Any], shape: dict[str, Any]) -> str:
    """The file stem of a verdict: a hash of the fingerprint and the run's shape.

    Example:
        >>> len(cache_key({"cpu": "x"}, {"height": 64}))
        24
    """
    text = json.dumps({"machine": fingerprint, "shape": shape}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cache_path(fingerprint: dict[str, Any], shape: dict[str, Any]) -> Path:
    """The file of the verdict for ``fingerprint`` and ``shape``."""
    return cache_dir() / f"{cache_key(fingerprint, shape)}.json"


def _seconds(value: Any) -> tuple[float, ...]:
    if not isinstance(value, list) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) and 0 < x < 1e6 for x in value
    ):
        raise ValueError("expected a list of positive seconds")
    return tuple(float(x) for x in value)


def read_cached(fingerprint: dict[str, Any], shape: dict[str, Any]) -> Probe | None:
    """The cached verdict for ``fingerprint`` and ``shape``, or None (none, or unreadable).

    A file that is not a verdict of this fingerprint and shape (damaged, edited, another
    format) counts as none: the run times the steps again and replaces it.
    """
    path = cache_path(fingerprint, shape)
    if not path.is_file():
        return None
    try:
        doc = loads_json(read_text_file(path, "cached verdict", CACHE_MAX_BYTES), str(path))
        if not isinstance(doc, dict) or doc.get("format") != CACHE_FORMAT:
            return None
        if doc.get("machine") != fingerprint or doc.get("shape") != shape:
            return None
        naive, fused = _seconds(doc["naive_s"]), _seconds(doc["fused_s"])
        errors = doc.get("errors") or {}
        if not isinstance(errors, dict) or not (naive or fused):
            return None
        source = str(doc.get("source", "probe"))
        warmup = int(doc.get("warmup", PROBE_WARMUP))
    except (ArchtoolsError, KeyError, TypeError, ValueError):
        return None
    return Probe(naive, fused, source, True, str(path), 0.0, warmup,
                 {str(k): str(v) for k, v in errors.items()})  # fmt: skip


def write_cached(fingerprint: dict[str, Any], shape: dict[str, Any], probe: Probe) -> Path | None:
    """Keep ``probe``'s figures as the verdict for ``fingerprint`` and ``shape`` (atomic).

    Returns:
        The file, or None where the cache directory cannot be written (the run goes on).
    """
    path = cache_path(fingerprint, shape)
    doc = {
        "format": CACHE_FORMAT,
        "machine": fingerprint,
        "shape": shape,
        "naive_s": list(probe.naive_s),
        "fused_s": list(probe.fused_s),
        "faster": probe.faster,
        "source": probe.source,
        "warmup": probe.warmup,
        "errors": probe.errors,
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(doc, indent=1) + "\n")
    except (OSError, ArchtoolsError):
        return None
    return path


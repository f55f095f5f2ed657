"""The builder of the native kernels: ``csrc/*.c`` compiled into one shared library, cached.

The C sources ship as package data in ``archtools/nn/fused/csrc/`` (``archtools_kernels.h``
declares what Python calls and the return codes). :func:`compile_library` compiles them
with the system C compiler (``$CC``, else ``cc`` or ``gcc``; no torch headers, no ninja) in
one call, into ``$ARCHTOOLS_CACHE_DIR/kernels`` (default ``~/.cache/archtools/kernels``).
The file name holds the instruction set and a hash of the sources, the compiler command and
the CPU's feature flags, so a changed source or another machine gets its own build; the
compiler's ``-Wall`` warnings are kept beside it (``.log``) and printed to stderr when
``ARCHTOOLS_DEBUG=1``.

``ARCHTOOLS_NATIVE_ISA`` selects the build (:data:`ISAS`):

- ``auto`` (default): ``-march=native``, with AVX-512 where the CPU has it;
- ``avx2``: ``-march=native -mno-avx512f``, the build without AVX-512 (the kernels' AVX-512
  paths compiled out) on any CPU;
- ``avx512``: the AVX-512 build; on a CPU without AVX-512F it is compiled for
  ``x86-64-v4`` and cannot run there (:func:`runnable` says why).

:func:`main` (``build.main(["--isa", "avx512"])``) compiles one build and prints where it is
(``.ci/run`` compiles the AVX-512 build this way on a CPU that cannot run it).

Example:
    >>> resolve_isa("auto", frozenset({"avx2", "avx512f"})), resolve_isa("auto", frozenset())
    ('avx512', 'generic')
    >>> isa_flags("avx2", frozenset({"avx2", "avx512f"}))
    ['-march=native', '-mno-avx512f']
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from archtools.errors import ArchtoolsError

ISAS: tuple[str, ...] = ("auto", "avx2", "avx512")
"""Values of ``ARCHTOOLS_NATIVE_ISA``."""
BASE_FLAGS = ["-O3", "-fPIC", "-shared", "-std=c99", "-fno-math-errno", "-fopenmp", "-Wall"]
"""``-fopenmp``: the library needs ``libgomp.so.1``, which the loader resolves to the copy
torch has already loaded (its own OpenMP runtime: the kernels share torch's threads)."""
PREFERRED = ["-mprefer-vector-width=512"]
"""Tried first: compilers otherwise vectorise with 256-bit registers on AVX-512 CPUs (the
depthwise weight gradient runs ~20% faster with 512); where no 512-bit unit exists the flag
changes nothing. A compiler that refuses it builds without it."""


def cpu_flags_line() -> str:
    """The ``flags`` line of ``/proc/cpuinfo`` (the platform's name where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return sys.platform


def cpu_features() -> frozenset[str]:
    """This CPU's feature flags (``avx2``, ``avx512f``, ...; empty where unknown)."""
    line = cpu_flags_line()
    return frozenset(line.split(":", 1)[1].split()) if ":" in line else frozenset()


def isa_setting() -> str:
    """``ARCHTOOLS_NATIVE_ISA`` (default ``auto``), checked against :data:`ISAS`."""
    isa = os.environ.get("ARCHTOOLS_NATIVE_ISA", "auto").strip().lower() or "auto"
    if isa not in ISAS:
        raise ArchtoolsError(
            f"must be one of {', '.join(ISAS)}, got {isa!r}", where="ARCHTOOLS_NATIVE_ISA"
        )
    return isa


def resolve_isa(isa: str, features: frozenset[str]) -> str:
    """The instruction set a build of setting ``isa`` uses on a CPU with ``features``.

    ``avx512`` (the kernels' AVX-512 paths), ``avx2`` or ``generic`` (neither).
    """
    if isa == "avx512" or (isa == "auto" and "avx512f" in features):
        return "avx512"
    return "avx2" if "avx2" in features else "generic"


def isa_flags(isa: str, features: frozenset[str]) -> list[str]:
    """The ``-m`` flags of a build of setting ``isa`` on a CPU with ``features``."""
    if isa == "avx2":
        return ["-march=native", "-mno-avx512f"]
    if isa == "avx512" and "avx512f" not in features:
        return ["-march=x86-64-v4", "-mtune=native"]  # compiled here, runnable elsewhere
    return ["-march=native"]


def source_dir() -> Path:
    """The directory of the C sources (package data)."""
    return Path(str(resources.files("archtools.nn.fused").joinpath("csrc")))


def cache_dir() -> Path:
    """Where builds are kept: ``$ARCHTOOLS_CACHE_DIR/kernels`` (default ``~/.cache/archtools``)."""
    base = os.environ.get("ARCHTOOLS_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "archtools"
    )
    return Path(base) / "kernels"


def debug() -> bool:
    """Whether ``ARCHTOOLS_DEBUG=1`` asks for the compiler's warnings."""
    return os.environ.get("ARCHTOOLS_DEBUG", "") not in ("", "0")


@dataclass(frozen=True)
class Build:
    """A compiled library.

    Attributes:
        path: the shared library.
        isa: the setting it was built for (:data:`ISAS`).
        resolved: the instruction set it uses (:func:`resolve_isa`).
        command: the compiler command (sources and output left out).
        warnings: the compiler's diagnostics ('' when clean).
    """

    path: Path
    isa: str
    resolved: str
    command: tuple[str, ...]
    warnings: str


def runnable(build: Build, features: frozenset[str] | None = None) -> str:
    """'' when ``build`` can run on a CPU with ``features`` (default: this one), else why not."""
    feats = cpu_features() if features is None else features
    if build.resolved == "avx512" and "avx512f" not in feats:
        return (
            f"the AVX-512 build ({build.path.name}) was compiled, but this CPU has no "
            "AVX-512F: it cannot run here"
        )
    return ""


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise RuntimeError("no C compiler found (set CC)")
    return cc


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive lock on ``path`` (``flock``; where there is none, no lock: the build's
    ``os.replace`` still leaves one complete file)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _compile(cc: str, flags: list[str], sources: list[Path], out: Path, log: Path) -> list[str]:
    """Compile ``sources`` into ``out`` (its command and warnings into ``log``); the flags used."""
    c_files = [str(p) for p in sources if p.suffix == ".c"]
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        lib = Path(tmp) / "k.so"
        proc = None
        for extra in (PREFERRED, []):  # a compiler without the preference: plain flags
            cmd = [cc, *flags, *extra, f"-I{source_dir()}", *c_files, "-o", str(lib)]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode == 0:
                flags = [*flags, *extra]
                break
        assert proc is not None
        if proc.returncode != 0:
            raise RuntimeError(f"{cc} failed: {proc.stderr.strip()[:2000]}")
        Path(tmp, "k.log").write_text(" ".join([cc, *flags]) + "\n" + proc.stderr)
        os.replace(Path(tmp, "k.log"), log)
        os.replace(lib, out)  # atomic: a reader never sees a half-written library
    return flags


def compile_library(isa: str | None = None) -> Build:
    """Compile (or find in the cache) the library for ``isa`` (default :func:`isa_setting`).

    Raises:
        RuntimeError: no compiler, or the compiler failed (its first 2000 characters of
            output in the message).
        ArchtoolsError: an unknown ``isa``.
    """
    isa = isa_setting() if isa is None else isa
    if isa not in ISAS:
        raise ArchtoolsError(f"isa must be one of {', '.join(ISAS)}, got {isa!r}")
    features = cpu_features()
    cc = _compiler()
    sources = sorted(p for p in source_dir().iterdir() if p.suffix in (".c", ".h"))
    flags = [*BASE_FLAGS, *isa_flags(isa, features)]
    digest = hashlib.sha256()
    for part in [cc, *flags, *PREFERRED, cpu_flags_line()]:
        digest.update(part.encode() + b"\0")
    for src in sources:
        digest.update(src.name.encode() + b"\0" + src.read_bytes() + b"\0")
    resolved = resolve_isa(isa, features)
    out = cache_dir() / f"archtools_kernels_{resolved}_{digest.hexdigest()[:16]}.so"
    log = out.with_suffix(".log")
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with _locked(out.with_suffix(".lock")):  # concurrent processes compile it once
            if not out.exists():
                flags = _compile(cc, flags, sources, out, log)
    text = log.read_text() if log.exists() else ""
    first, _, warnings = text.partition("\n")
    command = tuple(first.split()) if first else (cc, *flags)
    if warnings.strip() and debug():
        print(f"archtools: compiler output for {out.name}:\n{warnings}", file=sys.stderr)
    return Build(out, isa, resolved, command, warnings.strip())


def main(argv: list[str] | None = None) -> int:
    """Compile one build and print its path, instruction set and warnings (CI)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--isa", choices=ISAS, default=None, help="default: ARCHTOOLS_NATIVE_ISA")
    args = parser.parse_args(argv)
    build = compile_library(args.isa)
    why = runnable(build)
    print(f"{build.path} (isa {build.isa} -> {build.resolved}; {why or 'runs on this CPU'})")
    if build.warnings:
        print(build.warnings)
    return 0

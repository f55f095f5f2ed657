"""The machine line of a latency measurement: CPU model, vector features, threads, runtime.

A latency figure means nothing without the machine it was measured on, so every measurement
and every latency table carries :func:`machine_info`; :func:`same_machine` compares two of them
on what changes the timings (CPU model, vector features, backend, its version, threads).
Torch-free: the runtime versions come from the installed packages' metadata.

Example:
    >>> info = machine_info("onnxruntime", threads=1)
    >>> info["threads"], info["backend"]
    (1, 'onnxruntime')
    >>> same_machine(info, dict(info, threads=2))
    False
    >>> "threads 1" in machine_line(info)
    True
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

VECTOR_FEATURES: tuple[str, ...] = (
    "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile",
)  # fmt: skip
"""The CPU flags named in a machine line (the ones the convolution kernels dispatch on)."""

BACKEND_PACKAGES: dict[str, str] = {
    "onnxruntime": "onnxruntime",
    "torch": "torch",
    "torch-compile": "torch",
}
"""The package whose version identifies each latency backend."""

_COMPARED: tuple[str, ...] = (
    "cpu", "features", "backend", "runtime_version", "threads", "gpu",
)  # fmt: skip


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _cpu() -> tuple[str, list[str]]:
    model = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model in ("", platform.machine(), "x86_64"):
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = set(value.split())
    return model, [f for f in VECTOR_FEATURES if f in flags]


def machine_info(backend: str, threads: int) -> dict[str, Any]:
    """This machine as plain JSON data, for ``backend`` run on ``threads`` intra-op threads.

    Keys: ``cpu`` (model name), ``features`` (the :data:`VECTOR_FEATURES` present), ``cpus``
    (logical CPUs), ``threads``, ``backend``, ``runtime_version`` (the backend package's),
    ``versions`` (onnxruntime, onnx, torch where installed), ``platform``.
    """
    cpu, features = _cpu()
    pkg = BACKEND_PACKAGES.get(backend, backend)
    return {
        "cpu": cpu,
        "features": features,
        "cpus": os.cpu_count(),
        "threads": threads,
        "backend": backend,
        "runtime_version": _version(pkg),
        "versions": {p: v for p in ("onnxruntime", "onnx", "torch") if (v := _version(p))},
        "platform": platform.platform(),
    }


def machine_line(info: dict[str, Any]) -> str:
    """One line: ``CPU (features) | N CPUs | backend version | threads T`` (``| GPU`` on one)."""
    feats = ", ".join(f.upper() for f in info.get("features", [])) or "no AVX2"
    has512 = "avx512f" in info.get("features", [])
    return (
        f"{info.get('cpu')} ({feats}{'' if has512 else '; no AVX-512'}) | "
        f"{info.get('cpus')} CPUs | {info.get('backend')} {info.get('runtime_version')} | "
        f"threads {info.get('threads')}{' | ' + str(info['gpu']) if info.get('gpu') else ''}"
    )


def same_machine(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two machine lines agree on everything that moves a latency figure."""
    return all(a.get(k) == b.get(k) for k in _COMPARED)


def load_line() -> str:
    """The 1-, 5- and 15-minute load averages, ``"2.1 2.4 2.7"`` (``"unknown"`` where the OS
    has none): what the benchmarks write beside a timing."""
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:
        return "unknown"

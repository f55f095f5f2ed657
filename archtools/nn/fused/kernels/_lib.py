"""Loading the native library, its return codes, and the argument checks of every wrapper.

The library (:mod:`archtools.nn.fused.kernels.build`) is compiled and loaded on the first
call of :func:`available`; ``ARCHTOOLS_NATIVE=0`` turns it off, and a build that cannot run
on this CPU (the AVX-512 one on a CPU without AVX-512F) is not loaded. The wrappers check
every tensor with :func:`check` before a pointer is handed to C: the kernels read raw
memory, so a wrong dtype, device, layout or shape would give wrong numbers, not an error.

Example:
    >>> import torch
    >>> try:
    ...     check(torch.zeros(3, 4).t(), "rows", "bn_stats", shape=(4, 3))
    ... except ArchtoolsError as exc:
    ...     print(str(exc).split(";")[0])
    bn_stats: rows is not contiguous (shape (4, 3), strides (1, 4))
    >>> STATUS[2]
    'a kernel wider than 15 (pad beyond the ring of rows)'
"""

from __future__ import annotations

import ctypes
import os
import subprocess
import threading
from collections.abc import Sequence

import torch
from torch import Tensor

from archtools.errors import ArchtoolsError
from archtools.nn.fused.kernels.build import Build, compile_library, runnable

STATUS: dict[int, str] = {
    1: "out of memory (a scratch allocation failed)",
    2: "a kernel wider than 15 (pad beyond the ring of rows)",
    3: "a size, kernel or stride the kernel does not take",
}
"""Meanings of the C return codes (``ak_status`` in ``csrc/archtools_kernels.h``; 0 is OK)."""

_SIGNATURES: dict[str, tuple[int, int]] = {  # (pointer arguments, then long arguments)
    "dw_wgrad": (3, 11),
    "bn_stats": (3, 3),
    "silu_affine": (4, 3),
    "bnsilu_backward": (11, 3),
    "silu_pool": (4, 5),
    "proj_forward": (7, 7),
    "proj_backward": (6, 7),
    "bnsilu_proj_backward": (14, 6),
    "dw_act": (4, 7),
}

SERIAL_MACS = 200_000
"""Below this many multiply-adds a kernel runs in the calling thread (no hand-off)."""

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_build: Build | None = None
_tried = False
_error = ""
_seconds = {"dw": 0.0, "bn": 0.0, "conv": 0.0}


def _load() -> tuple[ctypes.CDLL, Build]:
    build = compile_library()
    why = runnable(build)
    if why:
        raise RuntimeError(why)
    lib = ctypes.CDLL(str(build.path))
    for name, (ptrs, longs) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.c_void_p] * ptrs + [ctypes.c_long] * longs
    return lib, build


def disabled() -> bool:
    """Whether ``ARCHTOOLS_NATIVE=0`` turns the native kernels off."""
    return os.environ.get("ARCHTOOLS_NATIVE", "1").strip() == "0"


def available() -> bool:
    """Whether the native kernels can be used (compiled now if needed; False on any failure).

    ``ARCHTOOLS_NATIVE=0`` turns them off. :func:`load_error` says why they are not available.
    """
    global _lib, _build, _tried, _error
    if disabled():
        return False
    with _lock:
        if not _tried:
            _tried = True
            try:
                _lib, _build = _load()
            except (OSError, RuntimeError, ArchtoolsError, subprocess.SubprocessError) as exc:
                _error = str(exc)
                _lib = None
    return _lib is not None


def load_error() -> str:
    """Why the native kernels are not available ('' when they are, or were never tried)."""
    if disabled():
        return "ARCHTOOLS_NATIVE=0"
    return _error


def loaded_build() -> Build | None:
    """The build in use (None before :func:`available` loaded one)."""
    return _build


def native_seconds() -> dict[str, float]:
    """Wall seconds spent so far in this process in the native kernels, by kind (profiles).

    ``dw``: the depthwise weight gradient; ``bn``: the batch-norm + SiLU and projection
    kernels; ``conv``: the depthwise convs of :func:`~archtools.nn.fused.kernels.dw_act`.
    """
    return dict(_seconds)


def lib_or_raise() -> ctypes.CDLL:
    """The loaded library.

    Raises:
        RuntimeError: when the native kernels are not :func:`available`.
    """
    if not available() or _lib is None:
        raise RuntimeError(f"native kernels not available: {load_error() or 'disabled'}")
    return _lib


def par(work: int) -> int:
    """1: split the work among the OpenMP threads; 0: run it in the calling thread."""
    return int(work >= SERIAL_MACS and torch.get_num_threads() > 1)


def check_status(rc: int, name: str) -> None:
    """Raise for a non-zero return code of kernel ``name`` (:data:`STATUS`)."""
    if rc == 1:
        raise MemoryError(f"native kernel {name}: {STATUS[1]}")
    if rc != 0:
        raise ArchtoolsError(f"native kernel {name}: {STATUS.get(rc, f'unknown status {rc}')}")


def check(
    t: object,
    name: str,
    fn: str,
    shape: Sequence[int | None] | None = None,
    dtype: torch.dtype = torch.float32,
    contiguous: bool = True,
) -> Tensor:
    """``t`` itself when a kernel can read it raw, else an :class:`ArchtoolsError` naming it.

    Args:
        t: the argument.
        name: its name in ``fn``'s signature.
        fn: the wrapper.
        shape: the expected shape (None: any size in that dimension); None: any shape.
        dtype: the expected dtype.
        contiguous: whether it must be C-contiguous (read as rows); False for arguments the
            wrapper copies into a layout itself.
    """
    if not isinstance(t, Tensor):
        raise ArchtoolsError(f"{fn}: {name} must be a tensor, got {type(t).__name__}")
    if t.device.type != "cpu":
        raise ArchtoolsError(f"{fn}: {name} is on device {t.device}; the kernels take CPU tensors")
    if t.dtype != dtype:
        raise ArchtoolsError(f"{fn}: {name} is {t.dtype}; the kernel takes {dtype}")
    if shape is not None:
        ok = t.dim() == len(shape) and all(
            s is None or int(d) == s for d, s in zip(t.shape, shape, strict=True)
        )
        if not ok:
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ArchtoolsError(f"{fn}: {name} has shape {tuple(t.shape)}, expected {want}")
    if contiguous and not t.is_contiguous():
        raise ArchtoolsError(
            f"{fn}: {name} is not contiguous (shape {tuple(t.shape)}, strides {t.stride()}); "
            "the kernel reads it row by row"
        )
    return t


def vec(t: object, name: str, fn: str, length: int) -> Tensor:
    """A per-column float32 vector argument, made contiguous (a small copy where needed)."""
    return check(t, name, fn, shape=(length,), contiguous=False).detach().contiguous()

"""Native CPU kernels of the fused supernet: C sources in ``csrc/``, ctypes wrappers here.

The C code (``archtools/nn/fused/csrc/*.c``, interface and return codes in
``archtools_kernels.h``) is compiled on first use by :mod:`~archtools.nn.fused.kernels.build`
into a cache directory (about a second; ``ARCHTOOLS_NATIVE=0`` turns it off,
``ARCHTOOLS_NATIVE_ISA`` picks the build with or without AVX-512). Where no compiler is
found, :func:`available` returns False and :mod:`archtools.nn.fused` keeps its pure-torch
paths. The wrappers, by concern:

- :mod:`~archtools.nn.fused.kernels.dw`: the depthwise weight gradient
  (:func:`dw_weight_grad`) and depthwise convs of a BN + SiLU activation that is never
  stored, with their outputs' batch statistics (:func:`dw_act`);
- :mod:`~archtools.nn.fused.kernels.bn`: batch norm + SiLU over rows (:func:`bn_stats`,
  :func:`silu_affine`, :func:`silu_pool`, the two-pass :func:`bn_silu_backward`);
- :mod:`~archtools.nn.fused.kernels.proj`: narrow projections fused with Squeeze-Excite
  (:func:`proj_forward`, :func:`proj_backward`).

Every wrapper checks the dtype (float32), device (CPU), layout and shape of its arguments
and raises :class:`~archtools.errors.ArchtoolsError` naming the one that is wrong; a
non-zero C return code is raised with its meaning (:data:`STATUS`).

Rows are split among OpenMP threads: the library is built with ``-fopenmp`` and its
``libgomp.so.1`` resolves to the copy torch has loaded, so the kernels run on torch's own
thread pool (``torch.get_num_threads()``). Per-thread partial sums are added in thread order,
so results repeat exactly for a given thread count; they agree with oneDNN's to float
rounding.

Example:
    >>> import torch
    >>> ok = not available() or bool(torch.allclose(bn_stats(torch.ones(4, 3))[0], torch.ones(3)))
    >>> ok
    True
"""

from archtools.nn.fused.kernels._lib import (
    SERIAL_MACS,
    STATUS,
    available,
    disabled,
    load_error,
    loaded_build,
    native_seconds,
)
from archtools.nn.fused.kernels.bn import bn_silu_backward, bn_stats, silu_affine, silu_pool
from archtools.nn.fused.kernels.dw import DWOut, dw_act, dw_weight_grad
from archtools.nn.fused.kernels.proj import proj_backward, proj_forward

__all__ = [
    "SERIAL_MACS",
    "STATUS",
    "DWOut",
    "available",
    "bn_silu_backward",
    "bn_stats",
    "disabled",
    "dw_act",
    "dw_weight_grad",
    "load_error",
    "loaded_build",
    "native_seconds",
    "proj_backward",
    "proj_forward",
    "silu_affine",
    "silu_pool",
]

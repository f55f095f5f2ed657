"""The switches of the fused layers' code paths, as one value each layer holds.

:class:`FusedOptions` says whether the native kernels may run (:mod:`archtools.nn.fused.kernels`)
and from which sizes on the lean path gives them which stages; a
:class:`~archtools.nn.fused.layer.FastMixedLayer` holds one (``options``) and passes it to
every op it runs. Tests and benchmarks choose a path by giving another value
(``dataclasses.replace(layer.options, native=False)``), never by changing module state.

Example:
    >>> from dataclasses import replace
    >>> replace(DEFAULT_OPTIONS, native_proj_max_q=0).native_proj_max_q
    0
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from archtools.nn.fused import kernels

DW_ACT_MIN_PX = 256
"""Chunks whose input has at least this many pixels (16x16; at 128x128 input, layers 0-4)
run their depthwise convs through :func:`~archtools.nn.fused.kernels.dw_act`: each conv
applies its input's BN + SiLU on the fly and sums its output's statistics as it writes it
(three passes over memory fewer than activation, oneDNN conv and statistics; the Ghost
cheap conv and the main depthwise conv of the primary half read the expansion in one pass).
At 4x4 the padding dominates its rows (6.3 against 2.7 ms for a (8, 9600, 4, 4) pair), and
at 8x8 a step's layers were no faster (layer 8: 10% slower), hence the threshold (measured
on the AVX-512 CPU, ``reports/bench-supernet.md``)."""
FUSED_Q = 20
"""Projections with at most this many Ghost-primary outputs per candidate (``fpgnas-v1``
layers 0-3, the large ones) run Squeeze-Excite scaling, projection and their backward in the
native kernels (:func:`~archtools.nn.fused.kernels.proj_forward`): the activations of the main
depthwise BN + SiLU are recomputed on the fly and never stored. Wider ones are compute-bound
products that MKL serves better."""


@dataclass(frozen=True)
class FusedOptions:
    """Which code paths the fused layers take (the results agree to float32 rounding).

    Attributes:
        native: the native kernels may run (where they are available, on CPU float32);
            False: pure torch everywhere.
        native_conv_min_px: lean chunks whose input has at least this many pixels run their
            depthwise convs in :func:`~archtools.nn.fused.kernels.dw_act` (:data:`DW_ACT_MIN_PX`).
        native_proj_max_q: lean chunks whose projection has at most this many outputs per
            candidate run SE + projection in the native kernels (:data:`FUSED_Q`; 0: never).
    """

    native: bool = True
    native_conv_min_px: int = DW_ACT_MIN_PX
    native_proj_max_q: int = FUSED_Q

    def uses_native(self, t: Tensor) -> bool:
        """Whether the native kernels take ``t`` (CPU float32, allowed and available)."""
        return (
            self.native
            and t.dtype == torch.float32
            and t.device.type == "cpu"
            and kernels.available()
        )


DEFAULT_OPTIONS = FusedOptions()
"""Every path where it was measured faster."""

"""The fused supernet backend: each searchable layer's candidates computed as one group.

:class:`FastMixedLayer` (``layer``) replaces a naive :class:`~archtools.nn.blocks.MixedLayer`
with the same parameters and ``state_dict``. Its pieces: ``chunks`` (the candidates grouped
by depthwise kernel, and their autograd forward), ``lean`` / ``tail`` (the hand-written
backward passes that keep only the raw convolution outputs; ``lean_ops`` and ``lean_se``
their pieces), ``ops`` (the fused autograd functions), ``options`` (:class:`FusedOptions`,
the switches of the native code paths) and ``kernels`` (the ctypes wrappers of the native C
kernels in ``csrc/`` and their builder). Which implementation a run uses is decided by
:func:`archtools.nn.backend.choose_impl`.
"""

from archtools.nn.fused.layer import FastMixedLayer, apply_live, to_fast
from archtools.nn.fused.options import DEFAULT_OPTIONS, FusedOptions

__all__ = ["DEFAULT_OPTIONS", "FastMixedLayer", "FusedOptions", "apply_live", "to_fast"]

"""The fused supernet backend: each searchable layer's candidates computed as one group.

:class:`FastMixedLayer` (``layer``) replaces a naive :class:`~archtools.nn.blocks.MixedLayer`
with the same parameters and ``state_dict``; ``lean`` holds the hand-written backward passes
that keep only the raw convolution outputs, ``ops`` the fused autograd functions, and
``kernels`` the ctypes wrappers of the native C kernels (``csrc/``).
"""

from archtools.nn.fused.layer import FastMixedLayer, apply_live, to_fast

__all__ = ["FastMixedLayer", "apply_live", "to_fast"]

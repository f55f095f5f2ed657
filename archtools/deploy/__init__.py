"""Deployment: ONNX / TorchScript export of a spec's network, measured latency, latency tables.

torch, onnx and onnxruntime live here (the ``deploy`` extra); the tables this layer writes are
plain JSON that the torch-free layers read (:mod:`archtools.flops.latency_table`).

Example:
    >>> from archtools.deploy.parts import space_parts
    >>> space_parts(32, 32, 9)[1].name
    'stem'
"""

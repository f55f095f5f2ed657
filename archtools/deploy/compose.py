"""Whole-network ONNX models stitched from exported parts, for timing many architectures.

Exporting a uniformly sampled architecture (about 150 blocks) takes 1.5-3 minutes on this
machine; its latency does not depend on the weights' values. :class:`PartModels` exports each
part of the space once per table key (stem, each layer's candidates, the adds, the fusions, the
head) and :meth:`PartModels.network` wires copies of them into the network's graph: the layer
input feeds each selected candidate, their outputs are summed by ``Add`` nodes in order (as the
PyTorch layer sums them), the four taps feed the fusion, the fusion the head. Its output equals
the PyTorch network built with the same part weights (tested); :mod:`archtools.deploy.latency`
times it.

Example:
    >>> from archtools.space import Arch
    >>> pm = PartModels(32, 32, 9)
    >>> m = pm.network(Arch((1 << 18,) * 16, 0))
    >>> [i.name for i in m.graph.input], [o.name for o in m.graph.output]
    (['image'], ['heatmaps'])
"""

from __future__ import annotations

from functools import partial
from typing import Any

import torch

from archtools.deploy.parts import (
    Part,
    candidate_part,
    fusion_part,
    head_part,
    stem_part,
)
from archtools.deploy.runtime import TIMING_EXPORTER, onnx_bytes
from archtools.space.arch import Arch
from archtools.space.macro import FUSION_TAPS
from archtools.space.shapes import propagate

FIXED_PARTS = ("stem", "fusion", "head")
"""Parts whose nodes are named ``<part>/...`` in a wired network (``network`` below)."""


def candidate_prefix(layer: int, candidate: str) -> str:
    """Prefix of the nodes of one candidate of one layer in a wired network."""
    return f"l{layer}/{candidate}/"


def add_name(layer: int, j: int) -> str:
    """Name of the ``j``-th ``Add`` node (and its output) of a layer in a wired network."""
    return f"l{layer}/sum{j}"


class PartModels:
    """Exported part models of the space at one resolution, made on demand and kept.

    Args:
        height, width, keypoints: the network's input and heatmap count.
        seed: the parts' initialisation seed.
        exporter: the exporter of the parts.

    Attributes:
        modules: table key -> the PyTorch part that was exported (for equality checks).
    """

    def __init__(
        self, height: int, width: int, keypoints: int, seed: int = 0,
        exporter: str = TIMING_EXPORTER,
    ) -> None:  # fmt: skip
        self.shapes = propagate(height, width)
        self.keypoints = keypoints
        self.exporter = exporter
        self._gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self._models: dict[str, Any] = {}
        self.modules: dict[str, torch.nn.Module] = {}

    def _model(self, part: Part) -> Any:
        import onnx

        if part.key not in self._models:
            data, _, _ = onnx_bytes(part.module.eval(), part.inputs, exporter=self.exporter)
            self._models[part.key] = onnx.load_from_string(data)
            self.modules[part.key] = part.module
        return self._models[part.key]

    def _get(self, key: str, make: Any) -> Any:
        return self._models[key] if key in self._models else self._model(make())

    def network(self, arch: Arch) -> Any:
        """The ONNX ``ModelProto`` of ``arch``'s network, wired from the part models."""
        import onnx
        from onnx import compose, helper

        from archtools.flops.latency_table import (
            candidate_key,
            fusion_key,
            head_key,
            stem_key,
        )

        s, g, k = self.shapes, self._gen, self.keypoints
        nodes: list[Any] = []
        inits: list[Any] = []
        opsets: dict[str, int] = {}

        def place(model: Any, prefix: str, inputs: list[str]) -> str:
            m = compose.add_prefix(model, prefix)
            for imp in m.opset_import:
                opsets[imp.domain] = max(opsets.get(imp.domain, 0), imp.version)
            for src, dst in zip(inputs, m.graph.input, strict=True):
                nodes.append(helper.make_node("Identity", [src], [dst.name]))
            nodes.extend(m.graph.node)
            inits.extend(m.graph.initializer)
            return str(m.graph.output[0].name)

        x = place(self._get(stem_key(s), lambda: stem_part(s, 1, g)), "stem/", ["image"])
        taps: list[str] = []
        for ls in s.layers:
            i = ls.layer.index
            outs = []
            for name in arch.layer_names(i):
                key = candidate_key(ls, name)
                model = self._get(key, partial(candidate_part, ls, name, 1, g))
                outs.append(place(model, candidate_prefix(i, name), [x]))
            acc = outs[0]
            for j, o in enumerate(outs[1:]):
                acc_next = add_name(i, j)
                nodes.append(helper.make_node("Add", [acc, o], [acc_next], name=acc_next))
                acc = acc_next
            x = acc
            if i in FUSION_TAPS:
                taps.append(x)
        f = arch.fusion
        x = place(self._get(fusion_key(f, s), lambda: fusion_part(s, f, 1, g)), "fusion/", taps)
        y = place(self._get(head_key(s, k), lambda: head_part(s, k, 1, g)), "head/", [x])
        nodes.append(helper.make_node("Identity", [y], ["heatmaps"]))
        h, w = s.input_hw
        graph = helper.make_graph(
            nodes, "fpgnas", [helper.make_tensor_value_info("image", onnx.TensorProto.FLOAT,
                                                            [1, 3, h, w])],
            [helper.make_tensor_value_info("heatmaps", onnx.TensorProto.FLOAT, None)], inits,
        )  # fmt: skip
        ops = [helper.make_opsetid(d, v) for d, v in opsets.items()]
        return helper.make_model(graph, opset_imports=ops, producer_name="archtools.compose")

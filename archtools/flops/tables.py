"""Cost tables of the whole space and of one architecture.

:func:`space_costs` gives, at one resolution and under one convention, the FLOPs and params of
every candidate on every layer (a 16 x 19 integer array), of the 4 fusions, and of the fixed
stem and head. Everything else is derived from it: the cost of a discrete architecture
(:func:`arch_cost`), the expected cost of a gated supernet (:func:`expected_flops`, which takes
real-valued weights and works on numpy arrays and torch tensors alike), and pandas tables.

Example:
    >>> sc = space_costs(64, 64)
    >>> sc.candidate_flops.shape, sc.convention
    ((16, 19), 'fvcore')
    >>> from archtools.space import SearchSpace
    >>> a = SearchSpace.full().unrank(0)
    >>> parts = int(sc.candidate_flops[:, 0].sum() + sc.fusion_flops[0])
    >>> arch_cost(a, 64, 64).total_flops == sc.fixed_flops + parts
    True
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any

import numpy as np

from archtools.flops.conventions import DEFAULT_CONVENTION, Convention, get_convention
from archtools.flops.network_ops import (
    candidate_ops,
    fusion_ops,
    head_ops,
    layer_sum_ops,
    stem_ops,
)
from archtools.flops.ops import Op
from archtools.space.arch import Arch
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES, NUM_CANDIDATES, NUM_FUSIONS
from archtools.space.macro import DEFAULT_PRESET, LAYERS, NUM_LAYERS, PRESETS
from archtools.space.shapes import NetworkShapes, propagate

if TYPE_CHECKING:
    import pandas as pd

DEFAULT_KEYPOINTS = PRESETS[DEFAULT_PRESET].keypoints


def _sum(ops: list[Op], conv: Convention, training: bool) -> tuple[int, int]:
    return sum(conv.flops(o, training) for o in ops), sum(o.params for o in ops)


@dataclass(frozen=True)
class SpaceCosts:
    """FLOPs and params of every part of the network at one resolution, one convention.

    Attributes:
        height, width: input resolution.
        keypoints: heatmap count K (the head's cost depends on it).
        convention: name of the FLOPs convention.
        shapes: the propagated shapes.
        candidate_flops, candidate_params: (16, 19) int64, layer x candidate (canonical order).
        fusion_flops, fusion_params: (4,) int64, in FUSION_NAMES order.
        stem_flops, stem_params, head_flops, head_params: the fixed parts.
        training: counted in training mode (for the conventions whose tool honours it).
    """

    height: int
    width: int
    keypoints: int
    convention: str
    shapes: NetworkShapes
    candidate_flops: np.ndarray
    candidate_params: np.ndarray
    fusion_flops: np.ndarray
    fusion_params: np.ndarray
    stem_flops: int
    stem_params: int
    head_flops: int
    head_params: int
    training: bool = False

    @property
    def fixed_flops(self) -> int:
        """FLOPs of stem + head (paid by every architecture)."""
        return self.stem_flops + self.head_flops

    @property
    def fixed_params(self) -> int:
        """Params of stem + head."""
        return self.stem_params + self.head_params

    @property
    def supernet_flops(self) -> int:
        """FLOPs of the whole supernet: every candidate and every fusion."""
        return int(self.candidate_flops.sum() + self.fusion_flops.sum()) + self.fixed_flops

    def layer_range(self, layer: int) -> tuple[int, int]:
        """(min, max) FLOPs of a non-empty subset of layer ``layer``: cheapest one, all 19."""
        row = self.candidate_flops[layer]
        return int(row.min()), int(row.sum())

    def min_max_flops(self) -> tuple[int, int]:
        """(min, max) total FLOPs over the whole space."""
        lo = sum(self.layer_range(i)[0] for i in range(NUM_LAYERS)) + int(self.fusion_flops.min())
        hi = sum(self.layer_range(i)[1] for i in range(NUM_LAYERS)) + int(self.fusion_flops.max())
        return lo + self.fixed_flops, hi + self.fixed_flops

    def candidate_frame(self) -> pd.DataFrame:
        """Long table: one row per (layer, candidate), with shapes, flops and params."""
        import pandas as pd

        rows = []
        for ls in self.shapes.layers:
            lay = ls.layer
            for j, name in enumerate(CANDIDATE_NAMES):
                rows.append(
                    {
                        "layer": lay.index,
                        "stage": lay.stage,
                        "candidate": name,
                        "in_shape": "x".join(map(str, ls.in_shape)),
                        "out_shape": "x".join(map(str, ls.out_shape)),
                        "stride": lay.stride,
                        "flops": int(self.candidate_flops[lay.index, j]),
                        "params": int(self.candidate_params[lay.index, j]),
                    }
                )
        df = pd.DataFrame(rows)
        df.attrs["convention"] = self.convention
        return df

    def fusion_frame(self) -> pd.DataFrame:
        """One row per fusion candidate."""
        import pandas as pd

        c, (h, w) = 64, self.shapes.fusion_hw
        df = pd.DataFrame(
            {
                "fusion": list(FUSION_NAMES),
                "out_shape": [f"{c}x{h}x{w}"] * NUM_FUSIONS,
                "flops": [int(x) for x in self.fusion_flops],
                "params": [int(x) for x in self.fusion_params],
            }
        )
        df.attrs["convention"] = self.convention
        return df


@lru_cache(maxsize=64)
def _space_costs(
    height: int, width: int, keypoints: int, convention: str, training: bool = False
) -> SpaceCosts:
    conv = get_convention(convention)
    shapes = propagate(height, width)
    cf = np.zeros((NUM_LAYERS, NUM_CANDIDATES), dtype=np.int64)
    cp = np.zeros_like(cf)
    for ls in shapes.layers:
        for j in range(NUM_CANDIDATES):
            cf[ls.layer.index, j], cp[ls.layer.index, j] = _sum(
                candidate_ops(ls.layer, j, ls.in_hw, ls.out_hw), conv, training
            )
    ff = np.zeros(NUM_FUSIONS, dtype=np.int64)
    fp = np.zeros_like(ff)
    for k in range(NUM_FUSIONS):
        ff[k], fp[k] = _sum(fusion_ops(k, shapes), conv, training)
    sf, sp = _sum(stem_ops(shapes), conv, training)
    hf, hp = _sum(head_ops(shapes, keypoints), conv, training)
    for arr in (cf, cp, ff, fp):
        arr.setflags(write=False)
    return SpaceCosts(
        height, width, keypoints, conv.name, shapes, cf, cp, ff, fp, sf, sp, hf, hp, training
    )


def space_costs(
    height: int,
    width: int,
    keypoints: int = DEFAULT_KEYPOINTS,
    convention: str | Convention = DEFAULT_CONVENTION,
    training: bool = False,
) -> SpaceCosts:
    """The cost table of the whole space at ``height`` x ``width`` (cached; arrays read-only).

    ``training`` counts training mode (batch norm in training under the conventions whose
    tool honours the mode; the others count as their tool does).
    """
    return _space_costs(height, width, keypoints, get_convention(convention).name, training)


def _like(ref: Any, table: np.ndarray) -> Any:
    """``table`` as the array type of ``ref``: a tensor on ref's device and dtype for torch."""
    new_tensor = getattr(ref, "new_tensor", None)  # torch, without importing it here
    return table if new_tensor is None else new_tensor(table, dtype=ref.dtype)


def expected_flops(costs: SpaceCosts, weights: Any, fusion_weights: Any) -> Any:
    """Expected FLOPs of a weighted supernet: ``sum w_li F_li + sum p_k F_k + F_stem+head``.

    Works with numpy arrays and torch tensors alike (only ``*``, ``+`` and ``.sum()`` are used),
    so the trainer's FLOPs term is this same code fed the live gate weights. A discrete
    architecture is the special case of 0/1 weights.

    Args:
        costs: the cost table.
        weights: (16, 19) array of candidate weights.
        fusion_weights: (4,) array of fusion weights (e.g. Gumbel-softmax probabilities).

    Returns:
        FLOPs (same array type as the inputs; a 0-d value).

    Example:
        >>> sc = space_costs(64, 64)
        >>> w = np.zeros((16, 19)); w[:, 18] = 1.0
        >>> p = np.array([1.0, 0, 0, 0])
        >>> parts = int(sc.candidate_flops[:, 18].sum() + sc.fusion_flops[0])
        >>> int(expected_flops(sc, w, p)) == sc.fixed_flops + parts
        True
    """
    cand = _like(weights, costs.candidate_flops)
    fus = _like(fusion_weights, costs.fusion_flops)
    return (weights * cand).sum() + (fusion_weights * fus).sum() + costs.fixed_flops


@dataclass(frozen=True)
class ArchCost:
    """The cost of one discrete architecture, keyed by path.

    Attributes:
        arch: the architecture.
        costs: the space table it was read from (resolution, convention).
        ops: every op of the architecture, in network order.
        flops_by_path: FLOPs per op path under ``costs.convention``.
    """

    arch: Arch
    costs: SpaceCosts
    ops: tuple[Op, ...]
    flops_by_path: dict[str, int] = field(repr=False)

    @property
    def convention(self) -> str:
        """Name of the FLOPs convention."""
        return self.costs.convention

    @property
    def total_flops(self) -> int:
        """Total FLOPs."""
        return sum(self.flops_by_path.values())

    @property
    def total_params(self) -> int:
        """Total learnable parameters."""
        return sum(o.params for o in self.ops)

    def by_layer(self) -> list[dict[str, int]]:
        """Per layer, {candidate name: FLOPs} of the selected candidates."""
        return [
            {
                n: int(self.costs.candidate_flops[i, CANDIDATE_NAMES.index(n)])
                for n in self.arch.layer_names(i)
            }
            for i in range(NUM_LAYERS)
        ]

    def layer_flops(self, layer: int) -> int:
        """FLOPs of one layer (the sum of its selected candidates)."""
        return sum(self.by_layer()[layer].values())

    def layer_params(self, layer: int) -> int:
        """Params of one layer."""
        m = self.arch.masks[layer]
        return int(
            sum(self.costs.candidate_params[layer, j] for j in range(NUM_CANDIDATES) if m >> j & 1)
        )

    @property
    def fusion_flops(self) -> int:
        """FLOPs of the selected fusion."""
        return int(self.costs.fusion_flops[self.arch.fusion])

    @property
    def fusion_params(self) -> int:
        """Params of the selected fusion."""
        return int(self.costs.fusion_params[self.arch.fusion])

    def by_candidate(self) -> dict[str, int]:
        """FLOPs per candidate name, summed over layers (plus ``fusion.<name>``, stem, head)."""
        out: dict[str, int] = defaultdict(int)
        for layer in self.by_layer():
            for n, f in layer.items():
                out[n] += f
        out[f"fusion.{self.arch.fusion_name}"] += self.fusion_flops
        out["stem"] += self.costs.stem_flops
        out["head"] += self.costs.head_flops
        return dict(out)

    def by_op(self) -> dict[str, int]:
        """FLOPs per op kind (kinds the convention counts as 0 appear with 0, never dropped)."""
        conv = get_convention(self.convention)
        out: dict[str, int] = defaultdict(int)
        for o in self.ops:
            out[o.kind.value] += conv.flops(o, self.costs.training)
        return dict(out)

    def uncounted_ops(self) -> dict[str, int]:
        """Op kinds the convention charges nothing for, with how many such ops there are."""
        conv = get_convention(self.convention)
        out: dict[str, int] = defaultdict(int)
        for o in self.ops:
            if not conv.counts(o.kind):
                out[o.kind.value] += 1
        return dict(out)


def as_arch(
    arch: Any, height: int | None, width: int | None, keypoints: int | None
) -> tuple[Arch, int, int, int]:
    """(arch, height, width, keypoints) of an :class:`Arch` or a spec (anything with
    ``to_arch()``, ``input`` and ``keypoints``, e.g. :class:`archtools.spec.ArchSpec`): the
    figures given win; a spec gives its own for those left out.

    Raises:
        ArchtoolsError: not an architecture, or an Arch without a resolution.
    """
    from archtools.errors import ArchtoolsError

    if isinstance(arch, Arch):
        if height is None or width is None:
            raise ArchtoolsError("an Arch has no resolution: give height and width")
        return arch, height, width, DEFAULT_KEYPOINTS if keypoints is None else keypoints
    to_arch = getattr(arch, "to_arch", None)
    if to_arch is None:
        raise ArchtoolsError(f"expected an Arch or an ArchSpec, got {type(arch).__name__}")
    h = arch.input.height if height is None else height
    w = arch.input.width if width is None else width
    return to_arch(), h, w, arch.keypoints if keypoints is None else keypoints


def arch_cost(
    arch: Any,
    height: int | None = None,
    width: int | None = None,
    keypoints: int | None = None,
    convention: str | Convention = DEFAULT_CONVENTION,
    training: bool = False,
) -> ArchCost:
    """The cost of a discrete architecture, with every op listed by path.

    Args:
        arch: an :class:`Arch`, or a spec (:class:`archtools.spec.ArchSpec`).
        height, width: the input resolution (a spec's own when left out).
        keypoints: heatmaps K (a spec's own, else 9, when left out).
        convention: the FLOPs convention.
        training: count training mode.

    Example:
        >>> from archtools.spec import ArchSpec
        >>> spec = ArchSpec.from_arch(Arch((1,) * 16, 0), name="s", height=64, width=64)
        >>> arch_cost(spec).total_flops == arch_cost(spec.to_arch(), 64, 64).total_flops
        True
    """
    arch, height, width, keypoints = as_arch(arch, height, width, keypoints)
    costs = space_costs(height, width, keypoints, convention, training)
    conv = get_convention(costs.convention)
    shapes = costs.shapes
    ops: list[Op] = stem_ops(shapes)
    for ls in shapes.layers:
        names = arch.layer_names(ls.layer.index)
        for n in names:
            ops += candidate_ops(ls.layer, n, ls.in_hw, ls.out_hw)
        ops += layer_sum_ops(LAYERS[ls.layer.index], len(names), ls.out_hw)
    ops += fusion_ops(arch.fusion, shapes)
    ops += head_ops(shapes, keypoints)
    by_path = {o.path: conv.flops(o, training) for o in ops}
    return ArchCost(arch, costs, tuple(ops), by_path)

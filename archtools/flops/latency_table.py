"""Latency tables: measured milliseconds per part, read without torch, used as a cost table.

A table (``archtools latency table``, built by :mod:`archtools.deploy.table`) is plain JSON: per
key, the count / mean / std / median of the part's measured latency in milliseconds, on one
machine line (:mod:`archtools.flops.machine`), one backend, thread count and resolution. Keys
follow once-for-all's latency tables (input and output shape, kernel, expansion, ghost kernel,
stride, identity skip, SE), so layers of the same shapes share an entry.

The predicted latency of an architecture is the table's sum (the medians, robust on a loaded
machine): one call's ``overhead`` + stem + per layer the selected candidates and one ``add`` per
extra candidate + fusion + head. :meth:`LatencyTable.to_costs` turns a table into a
:class:`LatencyCosts`, a :class:`~archtools.flops.SpaceCosts` whose entries are integer
nanoseconds, so the FLOPs machinery (expected cost of a gated supernet, the budget fit) reads
milliseconds through the same interface: each layer's ``add`` is folded into its candidates'
entries and taken back once from the stem's (exact, since no layer is empty), so a plain sum over
the selected entries is the prediction.

Example:
    >>> t = LatencyTable.synthetic(64, 64, 9)
    >>> c = t.to_costs()
    >>> c.candidate_flops.shape, c.unit
    ((16, 19), 'ns')
    >>> from archtools.space import SearchSpace
    >>> a = SearchSpace.full().unrank(5)
    >>> t.predict_ns(a) == arch_ns(c, a)
    True
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np

from archtools.errors import ArchtoolsError
from archtools.flops.machine import machine_line, same_machine
from archtools.flops.tables import SpaceCosts, space_costs
from archtools.io import atomic_write_text, loads_json, read_text_file
from archtools.space.arch import Arch
from archtools.space.candidates import (
    FUSION_NAMES,
    NUM_CANDIDATES,
    get_candidate,
    se_reduced,
)
from archtools.space.macro import (
    FUSION_CHANNELS,
    HEAD_KERNEL,
    IN_CHANNELS,
    NUM_LAYERS,
    SPACE_ID,
    STEM_CHANNELS,
    STEM_KERNEL,
    STEM_STRIDE,
)
from archtools.space.shapes import LayerShape, NetworkShapes, propagate

TABLE_FORMAT = "archtools.latency-table/1"
OVERHEAD_KEY = "overhead"
"""The cost of one runtime call on a trivial model (subtracted from each part, added once)."""
STATISTIC = "median_ms"
"""The statistic a prediction sums."""
NS_PER_MS = 1_000_000


class ForeignTableWarning(UserWarning):
    """A latency table used on a machine line other than the one it was measured on."""


def _shape(c: int, hw: tuple[int, int]) -> str:
    return f"{hw[0]}x{hw[1]}x{c}"


def candidate_key(ls: LayerShape, candidate: str | int) -> str:
    """The once-for-all style key of one candidate on one layer's shapes.

    Example:
        >>> candidate_key(propagate(64, 64).layers[1], "k5_e3_g3")
        'ghost_ib-input:32x32x16-output:16x16x24-expand:3-kernel:5-ghost:3-stride:2-idskip:0-se:4'
        >>> candidate_key(propagate(64, 64).layers[1], "skip")
        'skip-input:32x32x16-output:16x16x24-stride:2-proj:1'
    """
    c, lay = get_candidate(candidate), ls.layer
    io = f"input:{_shape(lay.cin, ls.in_hw)}-output:{_shape(lay.cout, ls.out_hw)}"
    if c.is_skip:
        return f"skip-{io}-stride:{lay.stride}-proj:{int(not lay.has_identity)}"
    return (
        f"ghost_ib-{io}-expand:{c.expansion}-kernel:{c.kernel}-ghost:{c.ghost_kernel}"
        f"-stride:{lay.stride}-idskip:{int(lay.has_identity)}-se:{se_reduced(lay.cin)}"
    )


def add_key(ls: LayerShape) -> str:
    """Key of one addition of two candidates' outputs on a layer (combining candidates)."""
    out = _shape(ls.layer.cout, ls.out_hw)
    return f"add-input:{out}x2-output:{out}"


def stem_key(shapes: NetworkShapes) -> str:
    """Key of the stem at these shapes."""
    return (
        f"stem-input:{_shape(IN_CHANNELS, shapes.input_hw)}-output:"
        f"{_shape(STEM_CHANNELS, shapes.stem_out)}-kernel:{STEM_KERNEL}-stride:{STEM_STRIDE}"
    )


def fusion_key(fusion: str | int, shapes: NetworkShapes) -> str:
    """Key of one fusion at these shapes (its four inputs, finest first)."""
    name = FUSION_NAMES[fusion] if isinstance(fusion, int) else fusion
    ins = ",".join(_shape(c, hw) for c, hw in shapes.fusion_inputs)
    return f"fusion:{name}-inputs:{ins}-output:{_shape(FUSION_CHANNELS, shapes.fusion_hw)}"


def head_key(shapes: NetworkShapes, keypoints: int) -> str:
    """Key of the head at these shapes with ``keypoints`` heatmaps."""
    hw = shapes.head_hw
    return (
        f"head-input:{_shape(FUSION_CHANNELS, hw)}-output:{_shape(keypoints, hw)}"
        f"-kernel:{HEAD_KERNEL}"
    )


def table_keys(height: int, width: int, keypoints: int) -> list[str]:
    """Every key a complete table holds at one resolution (no duplicates, network order)."""
    shapes = propagate(height, width)
    keys = [OVERHEAD_KEY, stem_key(shapes)]
    for ls in shapes.layers:
        keys += [candidate_key(ls, j) for j in range(NUM_CANDIDATES)] + [add_key(ls)]
    keys += [fusion_key(k, shapes) for k in range(len(FUSION_NAMES))]
    keys.append(head_key(shapes, keypoints))
    return list(dict.fromkeys(keys))


@dataclass(frozen=True)
class Entry:
    """One measured part: ``count`` timed runs, their mean, std and median (milliseconds)."""

    count: int
    mean_ms: float
    std_ms: float
    median_ms: float

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        return {"count": self.count, "mean_ms": self.mean_ms, "std_ms": self.std_ms,
                "median_ms": self.median_ms}  # fmt: skip


@dataclass(frozen=True)
class LatencyCosts(SpaceCosts):
    """A :class:`SpaceCosts` whose ``*_flops`` arrays are integer nanoseconds of a latency table.

    ``convention`` is ``fvcore`` only because its additions cost nothing, as a table's folded
    entries require (see the module docstring); ``unit`` says what the numbers are.

    Attributes:
        unit: ``"ns"``.
        machine: the machine line the table was measured on.
        source: the table's file, where it came from one.
    """

    unit: str = "ns"
    machine: dict[str, Any] = field(default_factory=dict)
    source: str | None = None


def arch_ns(costs: SpaceCosts, arch: Arch) -> int:
    """The plain sum of an architecture's entries in a cost table (FLOPs or nanoseconds)."""
    total = costs.fixed_flops + int(costs.fusion_flops[arch.fusion])
    for i, m in enumerate(arch.masks):
        total += sum(int(costs.candidate_flops[i, j]) for j in range(NUM_CANDIDATES) if m >> j & 1)
    return total


def _num(v: object, where: str, lo: float = 0.0) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < lo:
        raise ArchtoolsError(f"expected a number >= {lo:g}, got {v!r}", where)
    return float(v)


def _entry(v: object, where: str) -> Entry:
    if not isinstance(v, dict):
        raise ArchtoolsError("expected an object with count, mean_ms, std_ms, median_ms", where)
    for k in ("count", "mean_ms", "std_ms", "median_ms"):
        if k not in v:
            raise ArchtoolsError(f"missing key {k!r}", where)
    count = v["count"]
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ArchtoolsError(f"count must be a positive integer, got {count!r}", f"{where}.count")
    return Entry(count, *(_num(v[k], f"{where}.{k}") for k in ("mean_ms", "std_ms", "median_ms")))


@dataclass(frozen=True)
class LatencyTable:
    """A measured latency table at one resolution, on one machine line.

    Attributes:
        height, width, keypoints, batch: what was measured.
        backend, threads: the runtime and its intra-op threads.
        machine: :func:`~archtools.flops.machine.machine_info` of the measuring machine.
        entries: key -> :class:`Entry`.
        extra: the rest of the JSON (protocol, additivity check, timing), kept as is.
        source: the file read, if any.
    """

    height: int
    width: int
    keypoints: int
    batch: int
    backend: str
    threads: int
    machine: dict[str, Any]
    entries: dict[str, Entry]
    extra: dict[str, Any] = field(default_factory=dict)
    source: str | None = None

    @property
    def clock(self) -> str:
        """The clock the parts were timed with (``wall`` unless the protocol says ``cpu``)."""
        proto = self.extra.get("protocol")
        return str(proto.get("clock", "wall")) if isinstance(proto, dict) else "wall"

    @property
    def shapes(self) -> NetworkShapes:
        """The propagated shapes at the table's resolution."""
        return propagate(self.height, self.width)

    def ms(self, key: str) -> float:
        """The statistic (:data:`STATISTIC`) of one key, in ms."""
        try:
            return float(getattr(self.entries[key], STATISTIC))
        except KeyError:
            raise ArchtoolsError(f"latency table has no entry {key!r}", self.source) from None

    def part_ms(self, arch: Arch) -> dict[str, float]:
        """Predicted ms per part: overhead, stem, ``layer<i>`` (with its adds), fusion, head."""
        s = self.shapes
        out = {"overhead": self.ms(OVERHEAD_KEY), "stem": self.ms(stem_key(s))}
        for ls in s.layers:
            names = arch.layer_names(ls.layer.index)
            out[f"layer{ls.layer.index}"] = sum(self.ms(candidate_key(ls, n)) for n in names) + (
                len(names) - 1
            ) * self.ms(add_key(ls))
        out[f"fusion.{arch.fusion_name}"] = self.ms(fusion_key(arch.fusion, s))
        out["head"] = self.ms(head_key(s, self.keypoints))
        return out

    def predict_ns(self, arch: Arch) -> int:
        """Predicted latency in integer ns: the sum of :meth:`to_costs`' entries."""
        return arch_ns(self.to_costs(), arch)

    def predict_ms(self, arch: Arch) -> float:
        """Predicted latency in ms (:meth:`predict_ns` / 1e6)."""
        return self.predict_ns(arch) / NS_PER_MS

    def to_costs(self) -> LatencyCosts:
        """The table as a :class:`LatencyCosts` (integer ns, each layer's add folded in)."""
        s = self.shapes

        def ns(key: str) -> int:
            return round(self.ms(key) * NS_PER_MS)

        flops = space_costs(self.height, self.width, self.keypoints)
        cand = np.zeros((NUM_LAYERS, NUM_CANDIDATES), dtype=np.int64)
        adds = 0
        for ls in s.layers:
            a = ns(add_key(ls))
            adds += a
            for j in range(NUM_CANDIDATES):
                cand[ls.layer.index, j] = ns(candidate_key(ls, j)) + a
        fus = np.array([ns(fusion_key(k, s)) for k in range(len(FUSION_NAMES))], dtype=np.int64)
        for arr in (cand, fus):
            arr.setflags(write=False)
        stem = ns(OVERHEAD_KEY) + ns(stem_key(s)) - adds
        return LatencyCosts(
            self.height, self.width, self.keypoints, "fvcore", s, cand, flops.candidate_params,
            fus, flops.fusion_params, stem, flops.stem_params, ns(head_key(s, self.keypoints)),
            flops.head_params, False, "ns", dict(self.machine), self.source,
        )  # fmt: skip

    def check_machine(self, here: dict[str, Any]) -> bool:
        """Warn (:class:`ForeignTableWarning`, naming both machine lines) unless ``here`` matches.

        Returns:
            Whether the machine lines agree.
        """
        if same_machine(self.machine, here):
            return True
        warnings.warn(
            f"latency table {self.source or ''} was measured on [{machine_line(self.machine)}], "
            f"not on this machine [{machine_line(here)}]: its predictions may not hold here",
            ForeignTableWarning,
            stacklevel=2,
        )
        return False

    def check_resolution(self, height: int, width: int, keypoints: int) -> None:
        """Refuse a table measured at another resolution or keypoint count."""
        if (height, width, keypoints) != (self.height, self.width, self.keypoints):
            raise ArchtoolsError(
                f"latency table is for {self.height}x{self.width}, K={self.keypoints}; "
                f"the network is {height}x{width}, K={keypoints} (build a table at that size)",
                self.source,
            )

    def as_dict(self) -> dict[str, Any]:
        """The table's JSON document."""
        return {
            "format": TABLE_FORMAT,
            "space": SPACE_ID,
            "input": {"height": self.height, "width": self.width},
            "keypoints": self.keypoints,
            "batch": self.batch,
            "backend": self.backend,
            "threads": self.threads,
            "unit": "ms",
            "statistic": STATISTIC,
            "machine": self.machine,
            **self.extra,
            "entries": {k: e.as_dict() for k, e in self.entries.items()},
        }

    def save(self, path: str) -> None:
        """Write the table as JSON, atomically."""
        import json

        atomic_write_text(path, json.dumps(self.as_dict(), indent=1) + "\n")

    @classmethod
    def from_dict(cls, d: object, source: str | None = None) -> LatencyTable:
        """Parse and check a table's JSON: errors name the file and the JSON path."""
        if not isinstance(d, dict):
            raise ArchtoolsError("a latency table must be a JSON object", source)

        def at(p: str) -> str:
            return f"{source}: $.{p}" if source else f"$.{p}"

        for k in ("format", "input", "keypoints", "batch", "backend", "threads", "machine",
                  "entries"):  # fmt: skip
            if k not in d:
                raise ArchtoolsError(f"missing key {k!r}", at(k))
        if d["format"] != TABLE_FORMAT:
            raise ArchtoolsError(f"expected {TABLE_FORMAT!r}, got {d['format']!r}", at("format"))
        inp = d["input"]
        if not isinstance(inp, dict) or not {"height", "width"} <= set(inp):
            raise ArchtoolsError("expected {height, width}", at("input"))
        ints = {}
        for k, v in (("height", inp["height"]), ("width", inp["width"]),
                     ("keypoints", d["keypoints"]), ("batch", d["batch"]),
                     ("threads", d["threads"])):  # fmt: skip
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ArchtoolsError(f"expected a positive integer, got {v!r}", at(k))
            ints[k] = v
        if not isinstance(d["entries"], dict) or not isinstance(d["machine"], dict):
            raise ArchtoolsError("entries and machine must be objects", at("entries"))
        entries = {str(k): _entry(v, at(f"entries[{k!r}]")) for k, v in d["entries"].items()}
        missing = [k for k in table_keys(ints["height"], ints["width"], ints["keypoints"])
                   if k not in entries]  # fmt: skip
        if missing:
            raise ArchtoolsError(
                f"{len(missing)} parts missing, e.g. {missing[0]!r}", at("entries")
            )
        known = {"format", "space", "input", "keypoints", "batch", "backend", "threads", "unit",
                 "statistic", "machine", "entries"}  # fmt: skip
        return cls(
            ints["height"], ints["width"], ints["keypoints"], ints["batch"], str(d["backend"]),
            ints["threads"], dict(d["machine"]), entries,
            {k: v for k, v in d.items() if k not in known}, source,
        )  # fmt: skip

    @classmethod
    def load(cls, path: str) -> LatencyTable:
        """Read a table file (strict JSON, errors naming the file)."""
        text = read_text_file(path, "latency table")
        return cls.from_dict(loads_json(text, str(path)), str(path))

    @classmethod
    def synthetic(cls, height: int, width: int, keypoints: int) -> LatencyTable:
        """A table whose figures are the fvcore FLOPs / 1 GFLOP/s (for examples and docs only).

        It is marked ``synthetic`` in its machine line, so it never passes as a measurement.
        """
        s, fc = propagate(height, width), space_costs(height, width, keypoints)

        def e(flops: int) -> Entry:
            return Entry(1, flops / 1e6, 0.0, flops / 1e6)

        ent = {OVERHEAD_KEY: e(10_000), stem_key(s): e(fc.stem_flops),
               head_key(s, keypoints): e(fc.head_flops)}  # fmt: skip
        for ls in s.layers:
            ent[add_key(ls)] = e(ls.layer.cout * ls.out_hw[0] * ls.out_hw[1])
            for j in range(NUM_CANDIDATES):
                ent[candidate_key(ls, j)] = e(int(fc.candidate_flops[ls.layer.index, j]))
        for k in range(len(FUSION_NAMES)):
            ent[fusion_key(k, s)] = e(int(fc.fusion_flops[k]))
        machine = {"cpu": "synthetic (FLOPs / 1 GFLOP/s)", "features": [], "backend": "none",
                   "threads": 1, "runtime_version": None}  # fmt: skip
        created = datetime.now(timezone.utc).isoformat(timespec="seconds")
        return cls(height, width, keypoints, 1, "none", 1, machine, ent, {"created": created})


__all__ = [
    "OVERHEAD_KEY",
    "TABLE_FORMAT",
    "Entry",
    "ForeignTableWarning",
    "LatencyCosts",
    "LatencyTable",
    "add_key",
    "arch_ns",
    "candidate_key",
    "fusion_key",
    "head_key",
    "stem_key",
    "table_keys",
]

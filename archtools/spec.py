"""The discrete-architecture JSON spec (SPEC section 7): parse, validate, write, compact id.

A spec file holds one architecture of ``fpgnas-v1`` at one input size::

    {"format": "archtools.arch/1", "space": "fpgnas-v1", "name": "example",
     "input": {"height": 256, "width": 256}, "keypoints": 9,
     "layers": [["k3_e6_g3", "k5_e3_g5"], ["skip"], ...],   (16 lists)
     "fusion": "attention", "meta": {"free-form": "provenance"}}

In a file, ``format``, ``space``, ``input``, ``keypoints``, ``layers`` and ``fusion`` are
required; ``name`` is optional and defaults to ``"unnamed"`` (chosen here); ``meta`` is a free-form
JSON object (default ``{}``). The names of a layer are a set: an :class:`ArchSpec` keeps them in
canonical order (:data:`archtools.space.CANDIDATE_NAMES`), so two specs that differ only in that
order are equal; a duplicate name is an error.

Every bad spec is refused with an :class:`~archtools.errors.ArchtoolsError` whose one-line
message names the file (and line and column for malformed JSON), the JSON path
(``$.layers[3][1]``) and the fault. The structure is checked here, by hand, before pydantic sees
it, so pydantic's own ``ValidationError`` never reaches the caller of :func:`parse_spec`,
:func:`loads_spec`, :func:`load_spec`, the :class:`ArchSpec` constructor or its
``model_validate``/``model_validate_json`` (which are :func:`parse_spec`/:func:`loads_spec`).

Example:
    >>> spec = spec_from_id("fpgnas-v1:3:" + ".".join(["00010"] + ["40000"] * 15), name="ex")
    >>> spec.layers[0], spec.layers[1], spec.fusion, spec.input.height, spec.keypoints
    (['k3_e6_g3'], ['skip'], 'attention', 512, 9)
    >>> loads_spec(dumps_spec(spec)) == spec
    True
    >>> try:
    ...     loads_spec(dumps_spec(spec).replace('"skip"', '"skp"', 1), source="e.json")
    ... except ArchtoolsError as err:
    ...     print(err)
    e.json: $.layers[1][0]: unknown candidate 'skp' (did you mean 'skip'?)
"""

from __future__ import annotations

import difflib
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Final

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text, check_json_limits, loads_json, read_text_file
from archtools.space.arch import Arch, mask_from_names, names_from_mask
from archtools.space.candidates import (
    CANDIDATE_NAMES,
    FUSION_NAMES,
    NUM_CANDIDATES,
    fusion_index,
    get_candidate,
)
from archtools.space.macro import (
    DEFAULT_PRESET,
    MAX_SIZE,
    MIN_SIZE,
    NUM_LAYERS,
    SPACE_ID,
    get_preset,
)
from archtools.space.searchspace import SearchSpace

SPEC_FORMAT: Final = "archtools.arch/1"
"""The ``format`` value of a spec file."""
DEFAULT_NAME: Final = "unnamed"
"""The ``name`` of a spec that gives none (chosen here)."""
MIN_KEYPOINTS: Final = 1
SCHEMA_DIALECT: Final = "https://json-schema.org/draft/2020-12/schema"
_EXACT: Final = 2**53
"""Largest integral float read as an integer (``256.0`` is 256; JSON Schema agrees)."""

_CandidateName = Annotated[str, Field(json_schema_extra={"enum": list(CANDIDATE_NAMES)})]
_Layer = Annotated[
    list[_CandidateName],
    Field(min_length=1, max_length=NUM_CANDIDATES, json_schema_extra={"uniqueItems": True}),
]
_Size = Annotated[int, Field(strict=True, ge=MIN_SIZE, le=MAX_SIZE)]
_SIZE_DOC = f"Input resolution, each side {MIN_SIZE}..{MAX_SIZE}."


def _where(source: str | None, path: str) -> str:
    return f"{source}: {path}" if source else path


_JSON_KINDS: tuple[tuple[type | tuple[type, ...], str], ...] = (
    (bool, "boolean"), (int, "integer"), (float, "number"), (str, "string"),
    ((list, tuple), "array"), (dict, "object"), (type(None), "null"),
)  # boolean before integer: a bool is an int


def _kind(value: object) -> str:
    """The JSON type name of a value."""
    return next((n for t, n in _JSON_KINDS if isinstance(value, t)), type(value).__name__)


def _got(value: object) -> str:
    """``"boolean true"``, ``"string '256'"``, ``"array"``: what was found, short, one line."""
    kind = _kind(value)
    if kind in ("array", "object", "null"):
        return kind
    text = repr(value) if isinstance(value, str) else json.dumps(value, default=repr)
    return f"{kind} {text[:40] + '...' if len(text) > 40 else text}"


def _keys_hint(unknown: list[str], allowed: tuple[str, ...]) -> str:
    parts = []
    for k in unknown:
        close = difflib.get_close_matches(k, allowed, n=1, cutoff=0.7)
        parts.append(f"{k!r} (did you mean {close[0]!r}?)" if close else repr(k))
    return ", ".join(parts)


def _loc_path(loc: tuple[int | str, ...]) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc)


def _translate(
    exc: ValidationError, source: str | None, prefix: tuple[int | str, ...] = ()
) -> ArchtoolsError:
    """Pydantic's first error as a one-line :class:`ArchtoolsError` with a ``$.`` path.

    A safety net: the hand-written checks run first and leave pydantic nothing to refuse.
    """
    first = exc.errors()[0]
    path = _loc_path(prefix + tuple(first["loc"]))
    return ArchtoolsError(first["msg"].replace("\n", " "), where=_where(source, path))


class _Checker:
    """Checks one decoded spec, raising errors that name ``source`` and the JSON path."""

    def __init__(self, source: str | None) -> None:
        self.source = source

    def error(self, path: str, message: str) -> ArchtoolsError:
        return ArchtoolsError(message, where=_where(self.source, path))

    def obj(self, value: object, path: str, what: str) -> dict[str, Any]:
        if isinstance(value, InputSize):
            value = value.model_dump()
        if not isinstance(value, dict):
            raise self.error(path, f"expected {what}, got {_got(value)}")
        return value

    def keys(self, d: Mapping[str, Any], path: str, allowed: tuple[str, ...], where: str) -> None:
        unknown = [str(k) for k in d if k not in allowed]
        if unknown:
            noun = "key" if len(unknown) == 1 else "keys"
            hint = _keys_hint(unknown, allowed)
            raise self.error(path, f"unknown {where} {noun} {hint}; allowed: {', '.join(allowed)}")

    def get(self, d: Mapping[str, Any], key: str, path: str, hint: str = "") -> Any:
        if key not in d:
            raise self.error(path, f"missing required key {key!r}{hint}")
        return d[key]

    def string(self, value: object, path: str, what: str = "a string") -> str:
        if not isinstance(value, str):
            raise self.error(path, f"expected {what}, got {_got(value)}")
        return value

    def integer(self, value: object, path: str, lo: int, hi: int | None = None) -> int:
        if isinstance(value, float) and value.is_integer() and abs(value) <= _EXACT:
            value = int(value)  # 256.0 is the integer 256, as in JSON Schema
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(path, f"expected an integer, got {_got(value)}")
        if hi is None and value < lo:
            raise self.error(path, f"must be >= {lo}, got {value}")
        if hi is not None and not lo <= value <= hi:
            raise self.error(path, f"{value} out of range {lo}..{hi}")
        return value

    def constant(self, d: Mapping[str, Any], key: str, expected: str) -> str:
        path = f"$.{key}"
        value = self.string(self.get(d, key, "$", f" (expected {expected!r})"), path)
        if value != expected:
            raise self.error(path, f"unknown {key} {value!r} (expected {expected!r})")
        return value

    def input_size(self, value: object, path: str) -> dict[str, int]:
        d = self.obj(value, path, "an object {height, width}")
        self.keys(d, path, _INPUT_KEYS, "input")
        return {
            k: self.integer(self.get(d, k, path), f"{path}.{k}", MIN_SIZE, MAX_SIZE)
            for k in _INPUT_KEYS
        }

    def layer(self, value: object, path: str) -> list[str]:
        if not isinstance(value, list | tuple):
            raise self.error(path, f"expected an array of candidate names, got {_got(value)}")
        if not value:
            raise self.error(path, "empty layer (a layer selects at least one candidate)")
        seen: dict[int, int] = {}
        for j, name in enumerate(value):
            p = f"{path}[{j}]"
            self.string(name, p, "a candidate name (string)")
            index = get_candidate(name, where=_where(self.source, p)).index
            if index in seen:
                raise self.error(p, f"duplicate candidate {name!r} (also at {path}[{seen[index]}])")
            seen[index] = j
        return [CANDIDATE_NAMES[i] for i in sorted(seen)]

    def layers(self, value: object) -> list[list[str]]:
        path = "$.layers"
        if not isinstance(value, list | tuple):
            raise self.error(path, f"expected an array of {NUM_LAYERS} layers, got {_got(value)}")
        if len(value) != NUM_LAYERS:
            raise self.error(path, f"expected {NUM_LAYERS} layers, got {len(value)}")
        return [self.layer(v, f"{path}[{i}]") for i, v in enumerate(value)]

    def fusion(self, value: object) -> str:
        name = self.string(value, "$.fusion", "a fusion name (string)")
        fusion_index(name, where=_where(self.source, "$.fusion"))
        return name

    def meta(self, value: object) -> dict[str, Any]:
        d = self.obj(value, "$.meta", "an object")
        try:
            plain = json.loads(json.dumps(d, allow_nan=False)) == d
        except (TypeError, ValueError):
            plain = False
        if not plain:
            raise self.error("$.meta", "must be plain JSON (string keys, finite numbers, lists)")
        return d

    def spec(self, obj: object) -> dict[str, Any]:
        check_json_limits(obj, self.source)
        d = self.obj(obj, "$", "a JSON object (an architecture spec)")
        fmt = self.constant(d, "format", SPEC_FORMAT)
        space = self.constant(d, "space", SPACE_ID)
        self.keys(d, "$", _TOP_KEYS, "top-level")
        return {
            "format": fmt,
            "space": space,
            "name": self.string(d.get("name", DEFAULT_NAME), "$.name"),
            "input": self.input_size(self.get(d, "input", "$"), "$.input"),
            "keypoints": self.integer(self.get(d, "keypoints", "$"), "$.keypoints", MIN_KEYPOINTS),
            "layers": self.layers(self.get(d, "layers", "$")),
            "fusion": self.fusion(self.get(d, "fusion", "$")),
            "meta": self.meta(d.get("meta", {})),
        }


class InputSize(BaseModel):
    """The input resolution of a spec, each side an integer in 32..8192.

    Example:
        >>> InputSize(height=200, width=328)
        InputSize(height=200, width=328)
    """

    model_config = ConfigDict(
        extra="forbid", frozen=True, json_schema_extra={"description": _SIZE_DOC}
    )

    height: _Size = Field(description="Input height in pixels.")
    width: _Size = Field(description="Input width in pixels.")

    def __init__(self, **data: Any) -> None:
        _init_checked(self, _Checker(None).input_size(data, "input"), None, ("input",))


class ArchSpec(BaseModel):
    """One discrete architecture of ``fpgnas-v1`` at one input size (SPEC section 7).

    Constructing one validates it as :func:`parse_spec` does (``format`` and ``space`` may be
    left out here; they default to the only valid values) and stores each layer's names in
    canonical order.

    Attributes:
        format: always ``"archtools.arch/1"``.
        space: always ``"fpgnas-v1"``.
        name: a free label (default ``"unnamed"``).
        input: the input resolution.
        keypoints: number of keypoint heatmaps K (>= 1).
        layers: 16 lists of candidate names, each non-empty, canonical order.
        fusion: the fusion name.
        meta: free-form provenance (run id, budget, seed, threshold, ...).
    """

    model_config = ConfigDict(
        extra="forbid", frozen=True, json_schema_extra={"$schema": SCHEMA_DIALECT},
        title=f"archtools discrete architecture spec ({SPEC_FORMAT})",
    )

    format: str = Field(SPEC_FORMAT, json_schema_extra={"const": SPEC_FORMAT})
    space: str = Field(SPACE_ID, json_schema_extra={"const": SPACE_ID})
    name: str = Field(DEFAULT_NAME, strict=True, description="A free label.")
    input: InputSize
    keypoints: int = Field(strict=True, ge=MIN_KEYPOINTS, description="Keypoint heatmaps K.")
    layers: list[_Layer] = Field(min_length=NUM_LAYERS, max_length=NUM_LAYERS,
                                 description="Per layer, the selected candidate names (a set).")
    fusion: str = Field(json_schema_extra={"enum": list(FUSION_NAMES)}, description="The fusion.")
    meta: dict[str, Any] = Field(default_factory=dict, description="Free-form provenance.")

    def __init__(self, **data: Any) -> None:
        data = {"format": SPEC_FORMAT, "space": SPACE_ID, **data}
        _init_checked(self, _Checker(None).spec(data), None)

    @classmethod
    def model_validate(cls, obj: Any, *args: Any, **kwargs: Any) -> ArchSpec:
        """:func:`parse_spec` (pydantic's validation options do not apply)."""
        return parse_spec(obj)

    @classmethod
    def model_validate_json(
        cls, json_data: str | bytes | bytearray, *args: Any, **kwargs: Any
    ) -> ArchSpec:
        """:func:`loads_spec` (pydantic's validation options do not apply)."""
        text = json_data if isinstance(json_data, str) else bytes(json_data).decode("utf-8")
        return loads_spec(text)

    def to_arch(self) -> Arch:
        """The architecture as masks and a fusion index."""
        return Arch(tuple(mask_from_names(lay) for lay in self.layers), fusion_index(self.fusion))

    def compact_id(self) -> str:
        """The compact id of the architecture (SPEC section 6; not the resolution or K)."""
        return self.to_arch().compact_id()

    @classmethod
    def from_arch(
        cls,
        arch: Arch,
        *,
        name: str = DEFAULT_NAME,
        height: int | None = None,
        width: int | None = None,
        keypoints: int | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> ArchSpec:
        """The spec of an :class:`~archtools.space.Arch`.

        ``height``, ``width`` and ``keypoints`` default to the ``linemod`` preset's (512, 512, 9).

        Example:
            >>> a = Arch((0b101,) * 16, 0)
            >>> s = ArchSpec.from_arch(a, name="a", height=64, width=96, keypoints=4)
            >>> s.layers[0], s.to_arch() == a
            (['k3_e1_g3', 'k3_e3_g3'], True)
        """
        preset = get_preset(DEFAULT_PRESET)
        return cls(
            name=name,
            input={
                "height": preset.height if height is None else height,
                "width": preset.width if width is None else width,
            },
            keypoints=preset.keypoints if keypoints is None else keypoints,
            layers=[list(names_from_mask(m)) for m in arch.masks],
            fusion=arch.fusion_name,
            meta=dict(meta or {}),
        )


def _init_checked(
    model: BaseModel, checked: dict[str, Any], source: str | None, loc: tuple[str, ...] = ()
) -> None:
    try:
        BaseModel.__init__(model, **checked)
    except ValidationError as exc:  # pragma: no cover - the checks come first
        raise _translate(exc, source, loc) from None


_TOP_KEYS: Final[tuple[str, ...]] = tuple(ArchSpec.model_fields)
_INPUT_KEYS: Final[tuple[str, ...]] = tuple(InputSize.model_fields)


def parse_spec(obj: Any, source: str | None = None) -> ArchSpec:
    """Validate a decoded JSON value as a spec.

    Args:
        obj: the value ``json.load`` gave.
        source: where it came from (a file name), for the error messages.

    Returns:
        The spec, each layer's names in canonical order.

    Raises:
        ArchtoolsError: naming the source, the JSON path and the fault.

    Example:
        >>> parse_spec({"format": "archtools.arch/1", "space": "fpgnas-v1"}, source="a.json")
        Traceback (most recent call last):
        ...
        archtools.errors.ArchtoolsError: a.json: $: missing required key 'input'
    """
    checked = _Checker(source).spec(obj)
    spec = ArchSpec.__new__(ArchSpec)
    _init_checked(spec, checked, source)
    return spec


def loads_spec(text: str, source: str | None = None) -> ArchSpec:
    """Parse and validate spec JSON text.

    Malformed JSON is refused with the line and column; duplicate keys and ``NaN``/``Infinity``
    (which Python's json would accept) are refused too.

    Example:
        >>> loads_spec('{"format": "archtools.arch/1",\\n "space": }', source="a.json")
        Traceback (most recent call last):
        ...
        archtools.errors.ArchtoolsError: a.json:2:11: invalid JSON: Expecting value
    """
    obj = loads_json(text, source)
    return parse_spec(obj, source)


def load_spec(path: str | os.PathLike[str]) -> ArchSpec:
    """Read and validate a spec file; every error names the file.

    Only a regular file is read (a FIFO or a device is refused before it is opened), up to
    :func:`~archtools.io.max_read_bytes` (64 MiB unless ``$ARCHTOOLS_MAX_SPEC_BYTES`` says);
    nesting and integers are bounded as in :func:`~archtools.io.loads_json`.

    Example:
        >>> load_spec("/nonexistent/a.json")
        Traceback (most recent call last):
        ...
        archtools.errors.ArchtoolsError: /nonexistent/a.json: cannot read spec: file not found
    """
    return loads_spec(read_text_file(path, "spec"), source=str(Path(path)))


def validate_files(paths: Sequence[str | os.PathLike[str]]) -> list[dict[str, Any]]:
    """Check each spec file: one ``{path, valid, error, id}`` record per file, in order.

    Example:
        >>> validate_files(["/nonexistent/a.json"])[0]["error"]
        '/nonexistent/a.json: cannot read spec: file not found'
    """
    results: list[dict[str, Any]] = []
    for p in paths:
        try:
            cid: str | None = load_spec(p).compact_id()
            err: str | None = None
        except ArchtoolsError as exc:
            cid, err = None, str(exc)
        results.append({"path": str(p), "valid": err is None, "error": err, "id": cid})
    return results


def spec_to_dict(spec: ArchSpec) -> dict[str, Any]:
    """The canonical plain-JSON form: fixed key order, each layer in canonical order.

    Example:
        >>> list(spec_to_dict(spec_from_id(Arch((1,) * 16, 0).compact_id())))
        ['format', 'space', 'name', 'input', 'keypoints', 'layers', 'fusion', 'meta']
    """
    d = spec.model_dump(mode="json")
    # canonical already when built here; sorted again so that the writer never depends on it
    d["layers"] = [sorted(lay, key=lambda n: get_candidate(n).index) for lay in d["layers"]]
    return {k: d[k] for k in _TOP_KEYS}


def dumps_spec(spec: ArchSpec) -> str:
    """Canonical spec text: indent 2, one line per layer, trailing newline.

    Example:
        >>> print(dumps_spec(spec_from_id(Arch((1,) * 16, 0).compact_id())).splitlines()[10])
            ["k3_e1_g3"],
    """
    d = spec_to_dict(spec)

    def field(key: str, text: str) -> str:
        return f"  {json.dumps(key)}: " + text.replace("\n", "\n  ")

    parts = []
    for key, value in d.items():
        if key == "layers":
            rows = ",\n  ".join(json.dumps(lay, ensure_ascii=False) for lay in value)
            parts.append(field(key, f"[\n  {rows}\n]"))
        else:
            text = json.dumps(value, indent=2, ensure_ascii=False, allow_nan=False)
            parts.append(field(key, text))
    return "{\n" + ",\n".join(parts) + "\n}\n"


def save_spec(spec: ArchSpec, path: str | os.PathLike[str]) -> None:
    """Write :func:`dumps_spec` text to ``path`` atomically."""
    atomic_write_text(path, dumps_spec(spec))


def spec_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a spec file.

    ``format``, ``space``, ``input``, ``keypoints``, ``layers`` and ``fusion`` are required;
    candidate and fusion names are enumerated; layers hold unique names.

    Example:
        >>> s = spec_schema()
        >>> s["required"]
        ['format', 'space', 'input', 'keypoints', 'layers', 'fusion']
        >>> s["properties"]["layers"]["minItems"], s["additionalProperties"]
        (16, False)
    """
    schema = ArchSpec.model_json_schema()
    optional = {"name", "meta"}
    schema["required"] = [k for k in _TOP_KEYS if k not in optional]
    for key in ("format", "space"):  # required in a file: a default would mislead
        schema["properties"][key].pop("default", None)
    schema["description"] = (
        "One discrete architecture of the fpgnas-v1 search space (archtools SPEC section 7). "
        f"'name' defaults to {DEFAULT_NAME!r}; 'meta' is free-form provenance."
    )
    return {"$schema": schema.pop("$schema"), **schema}


def spec_from_id(
    compact_id: str,
    *,
    name: str | None = None,
    height: int | None = None,
    width: int | None = None,
    keypoints: int | None = None,
    meta: Mapping[str, Any] | None = None,
) -> ArchSpec:
    """The spec of a compact id; resolution and K default to the ``linemod`` preset.

    Example:
        >>> spec_from_id(Arch((1,) * 16, 2).compact_id(), height=64, width=64).fusion
        'se'
    """
    arch = Arch.from_compact_id(compact_id)
    name = DEFAULT_NAME if name is None else name
    return ArchSpec.from_arch(arch, name=name, height=height, width=width, keypoints=keypoints,
                              meta=meta)


SAMPLE_NAME_FORMAT: Final = "sample_{index:04d}"
"""Name of the ``index``-th sampled spec (also its file stem in ``archtools sample --out``)."""


def sample_specs(
    n: int,
    seed: int,
    height: int,
    width: int,
    keypoints: int,
    *,
    space: SearchSpace | None = None,
) -> list[ArchSpec]:
    """``n`` uniformly random specs of a space, reproducible one by one.

    Sample ``i`` is drawn from its own stream ``numpy.random.default_rng([seed, i])``, so it
    depends only on ``(seed, i)``, not on ``n``; its ``meta`` records ``sampler``, ``seed`` and
    ``index``.

    Args:
        n: number of specs (>= 0).
        seed: the seed (>= 0).
        height: input height.
        width: input width.
        keypoints: keypoint count.
        space: the space to sample (default: the full ``fpgnas-v1``).

    Returns:
        The specs, named ``sample_0000``, ``sample_0001``, ... (:data:`SAMPLE_NAME_FORMAT`).

    Example:
        >>> a, b = sample_specs(2, 7, 64, 64, 9)
        >>> a.name, a.meta, a == sample_specs(1, 7, 64, 64, 9)[0]
        ('sample_0000', {'sampler': 'uniform', 'seed': 7, 'index': 0}, True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ArchtoolsError(f"number of samples must be an integer >= 0, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ArchtoolsError(f"seed must be an integer >= 0, got {seed!r}")
    sp = SearchSpace.full() if space is None else space
    out = []
    for i in range(n):
        arch = sp.sample(1, np.random.default_rng([seed, i]))[0]
        meta = {"sampler": "uniform", "seed": seed, "index": i}
        name = SAMPLE_NAME_FORMAT.format(index=i)
        out.append(ArchSpec.from_arch(arch, name=name, height=height, width=width,
                                      keypoints=keypoints, meta=meta))
    return out

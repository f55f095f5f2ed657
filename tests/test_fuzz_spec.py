"""Fuzzing the spec loader, and the published schema against it (issue 20, finding 9).

* The loader (:func:`loads_spec`, :func:`parse_spec`) given any text or value either returns a
  spec or raises :class:`ArchtoolsError`: 10,000 generated documents (mutated good specs with
  odd types, unicode, huge and integral-float numbers, deep nesting, raw text), derandomized so
  CI runs the same fixed set every time.
* The schema (``archtools spec schema``) and the loader accept the same documents: every
  document generated from the schema loads, and every document the fuzzing finds that loads
  passes the schema.
"""

from __future__ import annotations

import copy
import json
import string
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from archtools.errors import ArchtoolsError
from archtools.io import MAX_INT_DIGITS
from archtools.space import Arch
from archtools.spec import ArchSpec, loads_spec, parse_spec, spec_schema, spec_to_dict

jsonschema = pytest.importorskip("jsonschema")

GOOD = spec_to_dict(ArchSpec.from_arch(Arch((0b101,) * 16, 1), name="g", height=64, width=96,
                                       keypoints=9, meta={"seed": 1}))
VALIDATOR = jsonschema.Draft202012Validator(spec_schema())
FUZZ_EXAMPLES = 10_000
"""Generated documents of the fuzz test (a fixed budget: derandomized, the same every run)."""

text = st.text(st.characters(exclude_categories=["Cs"]), max_size=20)  # any unicode, no surrogates
huge_int = st.builds(
    lambda n, sign: sign * (10**n - 1), st.integers(1, 6000), st.sampled_from([1, -1])
)
numbers = st.one_of(
    st.integers(-(2**70), 2**70),
    huge_int,
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, -0.0, 64.0, 256.0, 9.0, 1e300, 2.0**53, 2.0**53 + 2, 64.5, 1e-300]),
)
names = st.sampled_from(["skip", "k3_e1_g3", "attention", "fpgnas-v1", "archtools.arch/1"])
leaf = st.one_of(st.none(), st.booleans(), numbers, text, names)
values = st.recursive(
    leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(text, c, max_size=4), max_leaves=12
)


def _paths(d: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _paths(v, (*prefix, i))
    return out


GOOD_PATHS = _paths(GOOD)


@st.composite
def mutated(draw: st.DrawFn) -> Any:
    """A good spec with a few places replaced, removed or added to."""
    doc = copy.deepcopy(GOOD)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(GOOD_PATHS))
        if not path:
            return draw(values)
        parent = doc
        try:
            for p in path[:-1]:
                parent = parent[p]
            key = path[-1]
            action = draw(st.sampled_from(["replace", "delete", "add"]))
            if action == "replace":
                parent[key] = draw(values)
            elif action == "delete":
                del parent[key]
            elif isinstance(parent, dict):
                parent[draw(text)] = draw(values)
            else:
                parent.append(draw(values))
        except (KeyError, IndexError, TypeError, AttributeError):
            pass  # an earlier mutation changed the shape
    return doc


@st.composite
def deep(draw: st.DrawFn) -> str:
    """Nesting from 1 to 200,000 levels, of arrays or objects, where a spec value goes."""
    depth = draw(st.one_of(st.integers(1, 80), st.integers(80, 200_000)))
    opener, closer = draw(st.sampled_from([("[", "]"), ('{"a":', "}")]))
    inner = opener * depth + "0" + closer * depth
    where = draw(st.sampled_from(["meta", "input", "layers", "top", "name"]))
    if where == "top":
        return inner
    body = json.dumps(GOOD)
    return body.replace(f'"{where}": ', f'"{where}": {inner}, "x{where}": ', 1)


def _dumps(doc: Any) -> str:
    import sys

    old = sys.get_int_max_str_digits()
    sys.set_int_max_str_digits(0)  # the fuzzing writes integers of any size
    try:
        return json.dumps(doc, ensure_ascii=False)
    finally:
        sys.set_int_max_str_digits(old)


raw_text = st.one_of(
    st.text(st.characters(exclude_categories=["Cs"]), max_size=200),
    st.text(st.sampled_from(list('{}[]:,"0123456789.eE-+ \n\\u' + string.ascii_letters)),
            max_size=200),
    st.builds(lambda s, n: s.replace("1", "1" * n), st.just(_dumps(GOOD)), st.integers(1, 6000)),
)
documents = st.one_of(
    mutated().map(lambda d: ("value", d)),
    mutated().map(lambda d: ("text", _dumps(d))),
    deep().map(lambda t: ("text", t)),
    raw_text.map(lambda t: ("text", t)),
)


@pytest.mark.slow
@settings(max_examples=FUZZ_EXAMPLES, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(documents)
def test_loader_raises_only_its_own_error(doc: tuple[str, Any]) -> None:
    kind, value = doc
    try:
        spec = loads_spec(value, source="f.json") if kind == "text" else parse_spec(value, "f.json")
    except ArchtoolsError as err:
        line = str(err)
        assert line.startswith("f.json") and "\n" not in line, line
        return
    # what loads is a document the schema accepts too
    plain = json.loads(value) if kind == "text" else value
    assert not list(VALIDATOR.iter_errors(plain)), plain
    assert loads_spec(_dumps(spec_to_dict(spec))) == spec


any_json = st.recursive(
    st.one_of(
        st.none(), st.booleans(), st.integers(-(10**MAX_INT_DIGITS) + 1, 10**MAX_INT_DIGITS - 1),
        st.floats(allow_nan=False, allow_infinity=False), text,
    ),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(text, c, max_size=4),
    max_leaves=20,
)
"""Any JSON value inside the loader's resource limits (nesting, integer digits: limits of the
reader, like the file size cap, which a schema does not state)."""


def from_schema(schema: dict[str, Any], root: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Documents valid under ``schema``: the subset of JSON Schema the spec schema uses
    ($ref, const, enum, integer bounds, strings, arrays with bounds and uniqueness, objects with
    required, optional and additional properties). JSON Schema counts an integral number such
    as 256.0 as an integer, so integers come as floats too."""
    if "$ref" in schema:
        name = schema["$ref"].removeprefix("#/$defs/")
        return from_schema(root["$defs"][name], root)
    if "const" in schema:
        return st.just(schema["const"])
    if "enum" in schema:
        return st.sampled_from(schema["enum"])
    kind = schema.get("type")
    if kind == "integer":
        lo, hi = schema.get("minimum"), schema.get("maximum", 10**MAX_INT_DIGITS - 1)
        ints = st.integers(lo, hi)
        return st.one_of(ints, st.integers(lo, min(hi, 2**53)).map(float))
    if kind == "string":
        return text
    if kind == "array":
        items = from_schema(schema["items"], root)
        return st.lists(items, min_size=schema.get("minItems", 0),
                        max_size=schema.get("maxItems", 8),
                        unique=bool(schema.get("uniqueItems")))
    if kind == "object":
        props = schema.get("properties", {})
        required = set(schema.get("required", []))
        extra = schema.get("additionalProperties", True)

        @st.composite
        def obj(draw: st.DrawFn) -> dict[str, Any]:
            d = {k: draw(from_schema(v, root)) for k, v in props.items()
                 if k in required or draw(st.booleans())}
            if extra is True:
                more = draw(st.dictionaries(text, any_json, max_size=4))
                d.update({k: v for k, v in more.items() if k not in props})
            return d

        return obj()
    raise AssertionError(f"schema construct not covered: {schema}")


SCHEMA = spec_schema()


@settings(max_examples=500, derandomize=True, deadline=None, database=None,
          suppress_health_check=list(HealthCheck))
@given(from_schema(SCHEMA, SCHEMA))
def test_every_schema_valid_document_loads(doc: dict[str, Any]) -> None:
    assert not list(VALIDATOR.iter_errors(doc))  # the generator makes valid documents only
    spec = parse_spec(doc)
    assert loads_spec(_dumps(doc)) == spec


@pytest.mark.parametrize("value", [256.0, 256, 1e2])
def test_schema_and_loader_agree_on_integral_numbers(value: float) -> None:
    doc = {**copy.deepcopy(GOOD), "input": {"height": value, "width": 64}}
    assert not list(VALIDATOR.iter_errors(doc))
    assert parse_spec(doc).input.height == int(value)
    assert loads_spec(json.dumps(doc)).input.height == int(value)
    doc["input"]["height"] = value + 0.5
    assert list(VALIDATOR.iter_errors(doc))
    with pytest.raises(ArchtoolsError, match=r"\$\.input\.height: expected an integer"):
        parse_spec(doc)

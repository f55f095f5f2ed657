"""The discrete-architecture spec: validation messages, canonical writing, round trips, schema."""

from __future__ import annotations

import copy
import json
import os
import random
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from archtools.errors import ArchtoolsError
from archtools.space import CANDIDATE_NAMES, FULL_MASK, FUSION_NAMES, NUM_LAYERS, Arch, SearchSpace
from archtools.space.macro import DEFAULT_PRESET, MAX_SIZE, MIN_SIZE, PRESETS
from archtools.spec import (
    DEFAULT_NAME,
    SPEC_FORMAT,
    ArchSpec,
    InputSize,
    _translate,
    dumps_spec,
    load_spec,
    loads_spec,
    parse_spec,
    sample_specs,
    save_spec,
    spec_from_id,
    spec_schema,
    spec_to_dict,
)

SIDE = 64  # tiny input size used throughout
GOOD_ARCH = Arch(tuple((1 << (i % 19)) | (1 << 18) for i in range(NUM_LAYERS)), 3)


@pytest.fixture
def good() -> dict[str, Any]:
    """A valid spec as decoded JSON."""
    spec = ArchSpec.from_arch(
        GOOD_ARCH, name="good", height=SIDE, width=SIDE, keypoints=9, meta={"seed": 1}
    )
    return spec_to_dict(spec)


def _set(*keys: Any, value: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        target = d
        for k in keys[:-1]:
            target = target[k]
        target[keys[-1]] = value

    return mutate


def _pop(*keys: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(d: dict[str, Any]) -> None:
        target = d
        for k in keys[:-1]:
            target = target[k]
        del target[keys[-1]]

    return mutate


def _append(i: int, value: Any) -> Callable[[dict[str, Any]], None]:
    return lambda d: d["layers"][i].append(value)


# (mutation, JSON path, words the fault must contain)
BAD_SPECS: dict[str, tuple[Callable[[dict[str, Any]], None], str, tuple[str, ...]]] = {
    "format-missing": (_pop("format"), "$", ("missing", "'format'", SPEC_FORMAT)),
    "format-unknown": (_set("format", value="archtools.arch/2"), "$.format", ("unknown format",)),
    "format-not-string": (_set("format", value=1), "$.format", ("expected a string", "integer")),
    "space-unknown": (_set("space", value="fpgnas-v2"), "$.space", ("unknown space", "fpgnas-v1")),
    "space-missing": (_pop("space"), "$", ("missing", "'space'")),
    "layers-15": (lambda d: d["layers"].pop(), "$.layers", ("expected 16 layers", "got 15")),
    "layers-17": (lambda d: d["layers"].append(["skip"]), "$.layers", ("got 17",)),
    "layers-not-array": (_set("layers", value={"0": ["skip"]}), "$.layers", ("array", "object")),
    "layers-missing": (_pop("layers"), "$", ("missing", "'layers'")),
    "layer-empty": (_set("layers", 3, value=[]), "$.layers[3]", ("empty layer",)),
    "layer-not-list": (_set("layers", 5, value="skip"), "$.layers[5]", ("array", "string 'skip'")),
    "candidate-not-string": (_append(3, 7), "$.layers[3][2]", ("candidate name", "integer 7")),
    "candidate-null": (_append(0, None), "$.layers[0][2]", ("candidate name", "null")),
    "candidate-unknown": (
        _append(3, "k7_e6_g7"), "$.layers[3][2]", ("unknown candidate 'k7_e6_g7'", "did you mean")
    ),
    "candidate-duplicate": (
        _append(3, "skip"), "$.layers[3][2]", ("duplicate candidate 'skip'", "$.layers[3][1]")
    ),
    "fusion-unknown": (
        _set("fusion", value="atention"), "$.fusion", ("unknown fusion", "did you mean 'attention'")
    ),
    "fusion-not-string": (_set("fusion", value=3), "$.fusion", ("fusion name", "integer 3")),
    "fusion-missing": (_pop("fusion"), "$", ("missing", "'fusion'")),
    "input-missing": (_pop("input"), "$", ("missing", "'input'")),
    "input-not-object": (_set("input", value=[64, 64]), "$.input", ("object", "array")),
    "height-missing": (_pop("input", "height"), "$.input", ("missing", "'height'")),
    "width-missing": (_pop("input", "width"), "$.input", ("missing", "'width'")),
    "height-fraction": (
        _set("input", "height", value=64.5), "$.input.height", ("integer", "64.5")
    ),
    "height-string": (_set("input", "height", value="64"), "$.input.height", ("integer", "'64'")),
    "width-bool": (_set("input", "width", value=True), "$.input.width", ("integer", "boolean")),
    "height-small": (
        _set("input", "height", value=MIN_SIZE - 1),
        "$.input.height",
        ("out of range", f"{MIN_SIZE}.."),
    ),
    "width-large": (
        _set("input", "width", value=MAX_SIZE + 1),
        "$.input.width",
        ("out of range", f"..{MAX_SIZE}"),
    ),
    "input-unknown-key": (
        _set("input", "depth", value=3), "$.input", ("unknown input key 'depth'", "height, width")
    ),
    "keypoints-missing": (_pop("keypoints"), "$", ("missing", "'keypoints'")),
    "keypoints-string": (_set("keypoints", value="9"), "$.keypoints", ("integer", "'9'")),
    "keypoints-float": (_set("keypoints", value=9.5), "$.keypoints", ("integer", "9.5")),
    "keypoints-bool": (_set("keypoints", value=False), "$.keypoints", ("integer", "boolean")),
    "keypoints-zero": (_set("keypoints", value=0), "$.keypoints", (">= 1", "got 0")),
    "name-not-string": (_set("name", value=["a"]), "$.name", ("expected a string", "array")),
    "meta-not-object": (_set("meta", value="run 3"), "$.meta", ("expected an object", "string")),
    "unknown-top-keys": (
        lambda d: d.update(fussion="se", extra=1),
        "$",
        ("unknown top-level keys", "'fussion' (did you mean 'fusion'?)", "'extra'", "meta"),
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_bad_spec_file_names_file_path_and_fault(
    case: str, good: dict[str, Any], tmp_path: Path
) -> None:
    mutate, path, faults = BAD_SPECS[case]
    data = copy.deepcopy(good)
    mutate(data)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(data, indent=2), encoding="utf-8")
    with pytest.raises(ArchtoolsError) as info:
        load_spec(f)
    msg = str(info.value)
    assert msg.startswith(f"{f}: {path}: "), msg
    for word in faults:
        assert word in msg, (word, msg)
    assert "\n" not in msg
    # the same fault through the other entry points
    with pytest.raises(ArchtoolsError, match="^" + re.escape(f"src.json: {path}: ")):
        parse_spec(data, source="src.json")


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_constructor_refuses_the_same(case: str, good: dict[str, Any]) -> None:
    mutate, path, _ = BAD_SPECS[case]
    if case in ("format-missing", "space-missing"):
        pytest.skip("the constructor fills format and space")
    data = copy.deepcopy(good)
    mutate(data)
    with pytest.raises(ArchtoolsError) as info:
        ArchSpec(**data)
    assert str(info.value).startswith(f"{path}: ")


@pytest.mark.parametrize(
    "text", ["[]", "3", '"spec"', "null", "[1, 2]"], ids=["array", "int", "string", "null", "list"]
)
def test_not_an_object(text: str) -> None:
    with pytest.raises(ArchtoolsError, match=r"^s\.json: \$: expected a JSON object"):
        loads_spec(text, source="s.json")


@pytest.mark.parametrize(
    ("text", "where", "fault"),
    [
        ('{\n  "format": "archtools.arch/1",\n  "space": ,\n}', "s.json:3:12", "Expecting value"),
        ('{\n  "format": "archtools.arch/1"\n  "space": 1}', "s.json:3:3", "delimiter"),
        ("", "s.json:1:1", "empty document"),
        ("format: archtools.arch/1", "s.json:1:1", "Expecting value"),
    ],
)
def test_malformed_json_names_line_and_column(text: str, where: str, fault: str) -> None:
    with pytest.raises(ArchtoolsError) as info:
        loads_spec(text, source="s.json")
    msg = str(info.value)
    assert msg.startswith(f"{where}: invalid JSON: "), msg
    assert fault in msg and "\n" not in msg


def test_malformed_json_without_source_names_line() -> None:
    with pytest.raises(ArchtoolsError, match=r"^line 2:1: invalid JSON"):
        loads_spec('{"a": 1,\n}')


@pytest.mark.parametrize(
    ("text", "fault"),
    [('{"format": 1, "format": 2}', "duplicate key 'format'"), ('{"a": NaN}', "NaN"),
     ('{"a": -Infinity}', "Infinity")],
)
def test_json_that_python_would_accept_is_refused(text: str, fault: str) -> None:
    with pytest.raises(ArchtoolsError, match=r"^s\.json: invalid JSON: ") as info:
        loads_spec(text, source="s.json")
    assert fault in str(info.value)


def test_file_missing_directory_and_not_utf8(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json"
    with pytest.raises(ArchtoolsError, match="file not found") as info:
        load_spec(missing)
    assert str(info.value).startswith(str(missing))
    with pytest.raises(ArchtoolsError, match="is a directory") as info:
        load_spec(tmp_path)
    assert str(info.value).startswith(str(tmp_path))
    latin = tmp_path / "latin.json"
    latin.write_bytes(b'{"name": "caf\xe9"}')
    with pytest.raises(ArchtoolsError, match="not UTF-8") as info:
        load_spec(latin)
    assert str(info.value).startswith(str(latin))


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_file_unreadable(tmp_path: Path, good: dict[str, Any]) -> None:
    f = tmp_path / "locked.json"
    f.write_text(json.dumps(good))
    f.chmod(0)
    with pytest.raises(ArchtoolsError, match="cannot read spec") as info:
        load_spec(f)
    assert str(info.value).startswith(str(f))


def test_name_is_optional_and_meta_free_form(good: dict[str, Any]) -> None:
    del good["name"], good["meta"]
    spec = parse_spec(good)
    assert spec.name == DEFAULT_NAME and spec.meta == {}
    good["meta"] = {"run": "r1", "budget": 5.0, "nested": {"list": [1, None, True]}}
    assert parse_spec(good).meta == good["meta"]


@pytest.mark.parametrize(
    "meta", [{"x": float("nan")}, {"x": (1, 2)}, {1: "int key"}, {"x": object()}]
)
def test_meta_must_be_plain_json(meta: dict[Any, Any], good: dict[str, Any]) -> None:
    good["meta"] = meta
    with pytest.raises(ArchtoolsError, match=r"^\$\.meta: must be plain JSON"):
        ArchSpec(**good)


def test_input_size_and_constructor() -> None:
    assert InputSize(height=SIDE, width=2 * SIDE).width == 2 * SIDE
    with pytest.raises(ArchtoolsError, match=r"^input\.width: .*out of range"):
        InputSize(height=SIDE, width=MIN_SIZE - 1)
    spec = ArchSpec(
        input=InputSize(height=SIDE, width=SIDE), keypoints=3,
        layers=[["skip", "k3_e1_g3"]] * NUM_LAYERS, fusion="se",
    )
    assert spec.format == SPEC_FORMAT and spec.layers[0] == ["k3_e1_g3", "skip"]


def test_model_validate_is_parse_spec(good: dict[str, Any]) -> None:
    assert ArchSpec.model_validate(good) == parse_spec(good)
    assert ArchSpec.model_validate_json(json.dumps(good).encode()) == parse_spec(good)
    good["layers"][2] = []
    with pytest.raises(ArchtoolsError, match=r"^\$\.layers\[2\]: empty layer"):
        ArchSpec.model_validate(good)
    with pytest.raises(ArchtoolsError, match=r"^\$\.layers\[2\]: empty layer"):
        ArchSpec.model_validate_json(json.dumps(good))


def test_pydantic_errors_are_translated_to_paths() -> None:
    # the safety net behind the hand-written checks, on a real pydantic error
    from pydantic import TypeAdapter, ValidationError

    with pytest.raises(ValidationError) as info:
        TypeAdapter(dict[str, list[list[str]]]).validate_python({"layers": [["a"], ["b", 3]]})
    err = _translate(info.value, "f.json")
    assert str(err).startswith("f.json: $.layers[1][1]: ") and "\n" not in str(err)


def test_layer_order_is_canonicalised(good: dict[str, Any]) -> None:
    shuffled = copy.deepcopy(good)
    rng = random.Random(0)
    shuffled["layers"] = [["skip", *CANDIDATE_NAMES[:5]][::-1]] * NUM_LAYERS
    for lay in shuffled["layers"]:
        rng.shuffle(lay)
    spec = parse_spec(shuffled)
    canonical = [n for n in CANDIDATE_NAMES if n in shuffled["layers"][0]]
    assert all(lay == canonical for lay in spec.layers)
    assert spec == parse_spec({**shuffled, "layers": [canonical] * NUM_LAYERS})


def test_dumps_is_canonical(good: dict[str, Any]) -> None:
    spec = parse_spec(good)
    text = dumps_spec(spec)
    assert text.endswith("}\n") and not text.endswith("\n\n")
    assert json.loads(text) == spec_to_dict(spec)
    assert list(json.loads(text)) == list(ArchSpec.model_fields)
    assert text.splitlines()[1].startswith('  "format"')
    assert dumps_spec(loads_spec(text)) == text
    layer_lines = [ln.strip().rstrip(",") for ln in text.splitlines() if ln.startswith("    [")]
    assert [json.loads(ln) for ln in layer_lines] == spec.layers


def test_save_load_round_trip(good: dict[str, Any], tmp_path: Path) -> None:
    spec = parse_spec(good)
    f = tmp_path / "sub" / "a.json"
    save_spec(spec, f)
    assert load_spec(f) == spec
    assert f.read_text(encoding="utf-8") == dumps_spec(spec)
    assert [p.name for p in f.parent.iterdir()] == ["a.json"]  # no temporary left behind


def test_compact_id_and_spec_from_id_defaults() -> None:
    spec = spec_from_id(GOOD_ARCH.compact_id())
    preset = PRESETS[DEFAULT_PRESET]
    assert (spec.input.height, spec.input.width, spec.keypoints) == (
        preset.height, preset.width, preset.keypoints
    )
    assert spec.name == DEFAULT_NAME and spec.fusion == FUSION_NAMES[GOOD_ARCH.fusion]
    assert spec.to_arch() == GOOD_ARCH and spec.compact_id() == GOOD_ARCH.compact_id()
    with pytest.raises(ArchtoolsError, match="compact id"):
        spec_from_id("fpgnas-v1:9:00001")


names = st.text(st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=12)
json_leaf = st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(
    allow_nan=False, allow_infinity=False
) | names
metas = st.dictionaries(names, st.recursive(json_leaf, lambda c: st.lists(c, max_size=3)
                                             | st.dictionaries(names, c, max_size=3)), max_size=4)
archs = st.builds(
    lambda masks, f: Arch(tuple(masks), f),
    st.lists(st.integers(1, FULL_MASK), min_size=NUM_LAYERS, max_size=NUM_LAYERS),
    st.integers(0, len(FUSION_NAMES) - 1),
)


@settings(max_examples=60, deadline=None)
@given(
    arch=archs,
    name=names,
    hw=st.tuples(st.integers(MIN_SIZE, MAX_SIZE), st.integers(MIN_SIZE, MAX_SIZE)),
    k=st.integers(1, 64),
    meta=metas,
    seed=st.integers(0, 2**32),
)
def test_round_trip_property(
    arch: Arch, name: str, hw: tuple[int, int], k: int, meta: dict[str, Any], seed: int
) -> None:
    spec = ArchSpec.from_arch(arch, name=name, height=hw[0], width=hw[1], keypoints=k, meta=meta)
    again = loads_spec(dumps_spec(spec))
    assert again == spec and again.to_arch() == arch
    assert again.compact_id() == arch.compact_id()
    assert spec_from_id(spec.compact_id()).to_arch() == arch
    # order within a layer carries no meaning
    d = spec_to_dict(spec)
    rng = random.Random(seed)
    for lay in d["layers"]:
        rng.shuffle(lay)
    assert parse_spec(d) == spec


@settings(max_examples=25, deadline=None)
@given(arch=archs, layer=st.integers(0, NUM_LAYERS - 1))
def test_duplicates_are_refused_property(arch: Arch, layer: int) -> None:
    d = spec_to_dict(ArchSpec.from_arch(arch, height=SIDE, width=SIDE, keypoints=1))
    d["layers"][layer].append(d["layers"][layer][0])
    j = len(d["layers"][layer]) - 1
    with pytest.raises(ArchtoolsError, match=rf"^\$\.layers\[{layer}\]\[{j}\]: duplicate"):
        parse_spec(d)


def test_schema_required_keys() -> None:
    schema = spec_schema()
    assert schema["required"] == ["format", "space", "input", "keypoints", "layers", "fusion"]
    assert schema["properties"]["layers"]["items"]["items"]["enum"] == list(CANDIDATE_NAMES)
    assert schema["properties"]["fusion"]["enum"] == list(FUSION_NAMES)
    assert schema["additionalProperties"] is False
    json.dumps(schema)  # plain JSON


def test_schema_agrees_with_the_validator(good: dict[str, Any]) -> None:
    jsonschema = pytest.importorskip("jsonschema")
    schema = spec_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    assert not list(validator.iter_errors(good))
    for s in sample_specs(3, 0, SIDE, SIDE, 9):
        assert not list(validator.iter_errors(spec_to_dict(s)))
    for case, (mutate, _, _) in BAD_SPECS.items():
        data = copy.deepcopy(good)
        mutate(data)
        assert list(validator.iter_errors(data)), f"schema accepts bad spec {case}"


def test_sample_specs() -> None:
    specs = sample_specs(4, 11, SIDE, 2 * SIDE, 5)
    assert [s.name for s in specs] == [f"sample_{i:04d}" for i in range(4)]
    assert [s.meta for s in specs] == [
        {"sampler": "uniform", "seed": 11, "index": i} for i in range(4)
    ]
    assert all((s.input.height, s.input.width, s.keypoints) == (SIDE, 2 * SIDE, 5) for s in specs)
    assert len({s.compact_id() for s in specs}) == 4
    assert all(SearchSpace.full().contains(s.to_arch()) for s in specs)
    assert sample_specs(2, 11, SIDE, 2 * SIDE, 5) == specs[:2]  # sample i depends on (seed, i)
    assert sample_specs(1, 12, SIDE, 2 * SIDE, 5)[0] != specs[0]
    small = SearchSpace.restricted(allowed=["skip"], fusions=["se"])
    only = sample_specs(1, 0, SIDE, SIDE, 1, space=small)[0]
    assert only.layers == [["skip"]] * NUM_LAYERS and only.fusion == "se"
    with pytest.raises(ArchtoolsError):
        sample_specs(-1, 0, SIDE, SIDE, 1)
    with pytest.raises(ArchtoolsError):
        sample_specs(1, -1, SIDE, SIDE, 1)


def test_spec_is_torch_and_pandas_free() -> None:
    import subprocess
    import sys

    code = "import sys, archtools.spec; print('torch' in sys.modules, 'pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]

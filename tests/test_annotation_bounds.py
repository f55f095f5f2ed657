"""Annotation JSON and ``report --eval`` are read with the bounds of specs, naming the file.

Every reader (BOP ``scene_gt.json`` / ``scene_camera.json``, SPEED+ labels, the folder's
``keypoints.json``, ``synthetic.json``) and ``archtools report --eval`` refuse a file over the
size cap (``ARCHTOOLS_MAX_SPEC_BYTES``), nesting deeper than ``MAX_JSON_DEPTH``, an integer of
more than ``MAX_INT_DIGITS`` digits and duplicate keys, each in one line naming the file. The
files are the real exporters' output, edited.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from archtools.analysis.synth import synth_run
from archtools.cli.main import main
from archtools.data.bop import BopDataset
from archtools.data.export import export_bop, export_folder, export_speedplus
from archtools.data.folder import FolderDataset
from archtools.data.speedplus import SpeedPlusDataset
from archtools.data.synthetic import SyntheticDataset, read_descriptor, write_descriptor
from archtools.errors import ArchtoolsError
from archtools.io import MAX_INT_DIGITS, MAX_JSON_DEPTH, MAX_READ_BYTES_ENV

SYN = SyntheticDataset(2, 64, 64, seed=2)


def _bop(tmp: Path, name: str) -> tuple[Path, Callable[[], Any]]:
    root = export_bop(SYN, tmp / "bop")
    return root / "test" / "000001" / name, lambda: BopDataset(root, height=64, width=64)


def _speed(tmp: Path) -> tuple[Path, Callable[[], Any]]:
    root = export_speedplus(SYN, tmp / "speed")
    return root / "synthetic" / "validation.json", lambda: SpeedPlusDataset(
        root, height=32, width=32
    )


def _folder(tmp: Path) -> tuple[Path, Callable[[], Any]]:
    root = export_folder(SYN, tmp / "folder")
    return root / "keypoints.json", lambda: FolderDataset(root)


def _synthetic(tmp: Path) -> tuple[Path, Callable[[], Any]]:
    path = write_descriptor(tmp, n=2, height=64, width=64, keypoints=9, seed=1)
    return path, lambda: read_descriptor(tmp)


READERS: dict[str, Callable[[Path], tuple[Path, Callable[[], Any]]]] = {
    "bop scene_gt": lambda t: _bop(t, "scene_gt.json"),
    "bop scene_camera": lambda t: _bop(t, "scene_camera.json"),
    "speedplus labels": _speed,
    "folder keypoints": _folder,
    "synthetic descriptor": _synthetic,
}


def _deep(doc: Any) -> str:
    """The document, one of its values replaced by arrays nested past the bound."""
    nest = "[" * (MAX_JSON_DEPTH + 5) + "]" * (MAX_JSON_DEPTH + 5)
    return json.dumps({"_deep": 0, **doc} if isinstance(doc, dict) else [0, *doc]).replace(
        "0", nest, 1
    )


def _huge_int(doc: Any) -> str:
    big = "9" * (MAX_INT_DIGITS + 6)
    return json.dumps({"_n": 0, **doc} if isinstance(doc, dict) else [0, *doc]).replace(
        "0", big, 1
    )


def _duplicate(doc: Any) -> str:
    text = json.dumps(doc)
    if isinstance(doc, dict):  # the first key once more
        first = next(iter(doc))
        return "{" + json.dumps(first) + ": " + json.dumps(doc[first]) + ", " + text[1:]
    return "[" + _duplicate(doc[0]) + text[len(json.dumps(doc[0])) + 1 :]


EDITS: dict[str, tuple[Callable[[Any], str], str]] = {
    "depth": (_deep, f"nesting deeper than {MAX_JSON_DEPTH} levels"),
    "integer": (_huge_int, f"integer with {MAX_INT_DIGITS + 6} digits"),
    "duplicate": (_duplicate, "duplicate key"),
}


@pytest.mark.parametrize("edit", sorted(EDITS))
@pytest.mark.parametrize("reader", sorted(READERS))
def test_annotation_json_is_bounded(tmp_path: Path, reader: str, edit: str) -> None:
    path, read = READERS[reader](tmp_path)
    read()  # the file as exported is read
    change, match = EDITS[edit]
    path.write_text(change(json.loads(path.read_text())))
    with pytest.raises(ArchtoolsError, match=match) as exc:
        read()
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("reader", sorted(READERS))
def test_annotation_json_over_the_size_cap(
    tmp_path: Path, reader: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    path, read = READERS[reader](tmp_path)
    largest = max(p.stat().st_size for p in tmp_path.rglob("*.json"))
    path.write_text(path.read_text() + " " * (largest + 10 - path.stat().st_size))
    read()  # trailing blanks are JSON still
    monkeypatch.setenv(MAX_READ_BYTES_ENV, str(path.stat().st_size - 1))  # the largest file
    with pytest.raises(ArchtoolsError, match="larger than") as exc:
        read()
    assert str(path) in str(exc.value)
    monkeypatch.setenv(MAX_READ_BYTES_ENV, str(path.stat().st_size))
    read()  # at the cap it is read


def _report(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``archtools report ...`` through the CLI's entry point: exit code, stderr."""
    with pytest.raises(SystemExit) as exc:
        main(["report", *argv])
    return int(exc.value.code or 0), capsys.readouterr().err


def test_report_eval_is_bounded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    run = synth_run(tmp_path / "run", steps=4)
    ev = tmp_path / "eval.json"
    cases = {
        "[" * (MAX_JSON_DEPTH + 5) + "]" * (MAX_JSON_DEPTH + 5): "nesting deeper than",
        '{"n": ' + "9" * (MAX_INT_DIGITS + 1) + "}": "digits",
        '{"a": 1, "a": 2}': "duplicate key",
    }
    monkeypatch.delenv("ARCHTOOLS_DEBUG", raising=False)
    for text, match in cases.items():
        ev.write_text(text)
        code, err = _report([str(run), "--eval", str(ev), "-o", str(tmp_path / "rep")], capsys)
        assert code == 2, err
        assert len(err.strip().splitlines()) == 1 and match in err and str(ev) in err
    ev.write_text(json.dumps({"n_images": 2}) + " " * 4096)
    monkeypatch.setenv(MAX_READ_BYTES_ENV, "4096")
    code, err = _report([str(run), "--eval", str(ev), "-o", str(tmp_path / "rep")], capsys)
    assert code == 2 and "larger than 4,096 bytes" in err and str(ev) in err
    assert not (tmp_path / "rep" / "report.html").exists()  # nothing written half-way

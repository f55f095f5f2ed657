"""Reports: the HTML parses, every embedded image decodes, the Markdown twin and its images,
escaping of strings from files, the diff, eval and paper sections, the CLI."""

from __future__ import annotations

import base64
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import matplotlib.image
import pytest
from typer.testing import CliRunner

from archtools.analysis.discrete import discretize
from archtools.analysis.report import write_report
from archtools.analysis.synth import synth_run, synth_trace
from archtools.cli.main import app
from archtools.errors import ArchtoolsError
from archtools.spec import save_spec

RES = 64
EVIL = "<script>alert('x')</script>"
VOID = {"meta", "img", "br", "hr", "link", "input"}
PNG = b"\x89PNG\r\n\x1a\n"


class Checker(HTMLParser):
    """Collects errors: unbalanced tags, and the data: images."""

    def __init__(self) -> None:
        super().__init__()
        self.stack: list[str] = []
        self.errors: list[str] = []
        self.images: list[str] = []
        self.scripts = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "script":
            self.scripts += 1
        if tag == "img":
            self.images.append(dict(attrs)["src"] or "")
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag: str) -> None:
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> (open: {self.stack[-3:]})")
        else:
            self.stack.pop()


def _check_html(text: str) -> Checker:
    c = Checker()
    c.feed(text)
    c.close()
    assert c.errors == [] and c.stack == []
    assert c.scripts == 0
    assert not re.search(r"(src|href)=\"https?:", text)  # nothing fetched from the network
    return c


def _decode(src: str) -> bytes:
    assert src.startswith("data:image/png;base64,")
    data = base64.b64decode(src.split(",", 1)[1], validate=True)
    assert data.startswith(PNG)
    img = matplotlib.image.imread(io.BytesIO(data), format="png")
    assert img.ndim == 3 and img.shape[0] > 100
    return data


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("runs")
    a = synth_run(d / "run_a", steps=120, height=RES, width=RES, seed=1)
    b = synth_run(
        d / "run_b", steps=120, height=RES, width=RES, seed=2, fmt="parquet", config=False
    )
    spec = discretize(synth_trace(steps=60, height=RES, width=RES, seed=3), name=EVIL)
    save_spec(spec, d / "evil.json")
    return a, b, d / "evil.json"


def test_report_of_two_runs_with_diff_and_eval(tmp_path: Path, runs: tuple) -> None:
    a, b, _ = runs
    ev = tmp_path / "eval.json"
    eval_json = {  # the shape of `archtools eval --format json`
        "settings": {"spec": "<b>synthetic</b>", "layout": "synthetic"},
        "summary": {"n": 22, "mean_object_accuracy": 0.615, "add_s_accuracy": 0.6},
        "per_object": {
            "ape": {"n": 10, "add_s_accuracy": 0.5},
            "cat": {"n": 12, "add_s_accuracy": 0.7},
        },
        "records": [{"object_id": "ape", "add": 0.01 * i} for i in range(150)],
    }
    ev.write_text(json.dumps(eval_json))
    files = write_report([a, b], tmp_path / "rep", compare=b, eval_path=ev, resolution=(RES, RES))
    html = files.html.read_text(encoding="utf-8")
    c = _check_html(html)
    assert len(c.images) == len(files.images) >= 12
    for src, path in zip(c.images, files.images, strict=True):
        assert _decode(src) == path.read_bytes()
    md = files.markdown.read_text(encoding="utf-8")
    for rel in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        assert (files.markdown.parent / rel).read_bytes().startswith(PNG)
    # HTML escapes as entities, Markdown with backslashes (no entities: issue 28)
    for text, arrow, bold in ((html, "-&gt;", "&lt;b&gt;synthetic&lt;/b&gt;"),
                              (md, "->", "\\<b>synthetic\\</b>")):  # fmt: skip
        assert "version torch" in text and "version fvcore" in text and "version archtools" in text
        assert "fvcore" in text and "log10 92.1152" in text
        assert "reported in the FPG-NAS paper" in text and "90.69" in text
        assert f"Diff: run_a-step119 {arrow} run_b-step119" in text
        assert "Selection frequency over 2 inputs" in text and "Pose evaluation" in text
        assert "0.615 (mean_object_accuracy)" in text and "records (first 100 of 150)" in text
        assert bold in text
        assert "Threshold sensitivity" in text and "Per-layer FLOPs" in text
    assert "<b>synthetic" not in html and "&lt;" not in md and "&gt;" not in md
    assert "resolution (--resolution)" not in html  # the run with a config gives its own
    assert "64x64 (config (config.json))" in html and "64x64 (--resolution)" in html


def test_strings_from_files_are_escaped(tmp_path: Path, runs: tuple) -> None:
    _, _, evil = runs
    files = write_report([evil], tmp_path / "rep")
    html = files.html.read_text(encoding="utf-8")
    md = files.markdown.read_text(encoding="utf-8")
    c = _check_html(html)
    assert EVIL not in html and EVIL not in md.split("```")[0]
    assert "&lt;script&gt;" in html and "\\<script>" in md and "&lt;" not in md
    assert len(c.images) == 1  # a spec: its architecture drawing only
    assert all(p.name.isascii() and "<" not in p.name for p in files.images)


def test_bad_eval_file(tmp_path: Path, runs: tuple) -> None:
    _, _, evil = runs
    ev = tmp_path / "e.json"
    ev.write_text("[1, 2]")
    with pytest.raises(ArchtoolsError, match="JSON object"):
        write_report([evil], tmp_path / "rep", eval_path=ev)
    ev.write_text("{oops")
    with pytest.raises(ArchtoolsError, match="cannot read eval"):
        write_report([evil], tmp_path / "rep", eval_path=ev)


def test_cli_report(tmp_path: Path, runs: tuple) -> None:
    a, _, evil = runs
    r = CliRunner().invoke(
        app, ["report", str(a), "-o", str(tmp_path / "r"), "--compare", str(evil)]
    )
    assert r.exit_code == 0, r.output
    html = (tmp_path / "r" / "report.html").read_text(encoding="utf-8")
    _check_html(html)
    assert "archtools report" in html and "--compare" in html

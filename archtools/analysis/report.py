"""One-command reports of runs and specs: a self-contained HTML page and its Markdown twin.

:func:`write_report` reads each input (a run directory or a spec file), computes the metrics,
draws the figures and writes ``report.html`` (images embedded, inline CSS: it opens offline)
and ``report.md`` (images as files in ``img/`` beside it) into one directory. The report holds
the provenance (inputs, command, versions of archtools, torch and fvcore read from the
installed metadata, never by importing them), the FLOPs convention, the space and its exact
size, each input's final architecture with its per-layer FLOPs table and drawing, its gate
trajectories, FLOPs curve, polarisation, heatmap and threshold sensitivity, the selection
frequency over several inputs, a diff against a second spec or run, pose results from an eval
JSON, and the paper's reference numbers (SPEC section 10) beside ours, labelled as the paper's.
Every string that came from a file is escaped.

Example:
    >>> import tempfile, pathlib
    >>> from archtools.analysis.synth import synth_run
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> run = synth_run(d / "run", steps=40, height=64, width=64)
    >>> files = write_report([run], d / "rep")
    >>> files.html.name, files.markdown.name, len(files.images) >= 6
    ('report.html', 'report.md', True)
"""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Final

from archtools.analysis.discrete import DEFAULT_THRESHOLD
from archtools.analysis.document import Document, Heading, KeyValues, render_html, render_markdown
from archtools.analysis.report_sections import (
    diff_section,
    eval_section,
    frequency_section,
    reference_section,
    source_section,
)
from archtools.analysis.sources import Source, load_source
from archtools.errors import ArchtoolsError
from archtools.flops import get_convention
from archtools.io import (
    atomic_write_bytes,
    atomic_write_text,
    ensure_dir,
    loads_json,
    read_text_file,
)
from archtools.space import SearchSpace
from archtools.space.macro import SPACE_ID

VERSION_PACKAGES: Final = (
    "archtools",
    "torch",
    "fvcore",
    "numpy",
    "pandas",
    "pyarrow",
    "matplotlib",
    "networkx",
)
HTML_NAME: Final = "report.html"
MD_NAME: Final = "report.md"
IMAGE_DIR: Final = "img"


@dataclass
class ReportFiles:
    """What :func:`write_report` wrote."""

    html: Path
    markdown: Path
    images: list[Path]


def versions() -> dict[str, str]:
    """Installed versions (``importlib.metadata``; nothing is imported), and Python's."""
    out = {"python": platform.python_version()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def build_report(
    sources: Sequence[Source],
    *,
    compare: Source | None = None,
    eval_path: Path | None = None,
    threshold: float = DEFAULT_THRESHOLD,
    title: str | None = None,
    command: str | None = None,
) -> Document:
    """The report document of loaded inputs (see :func:`write_report`)."""
    if not sources:
        raise ArchtoolsError("a report needs at least one run or spec")
    eval_data = None
    if eval_path is not None:
        # the bounds of specs (size cap, nesting, integer length); refusals name the file
        try:
            eval_data = loads_json(read_text_file(eval_path, "eval results"), str(eval_path))
        except ArchtoolsError as exc:
            message = exc.message.removeprefix("cannot read eval results: ")
            raise ArchtoolsError(f"cannot read eval results: {message}", where=exc.where) from None
    doc = Document(title or f"archtools report: {', '.join(s.label for s in sources)}")
    sp = SearchSpace.full()
    used = sorted({s.convention for s in [*sources, *([compare] if compare else [])]})
    doc.add(
        Heading("Provenance"),
        KeyValues(
            [
                ("generated", datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")),
                ("command", command or "archtools.analysis.report.write_report"),
                *[
                    (f"input {k}", s.description or f"{s.path} ({s.kind})")
                    for k, s in enumerate(sources, 1)
                ],
                *(
                    [("compare", compare.description or f"{compare.path} ({compare.kind})")]
                    if compare
                    else []
                ),
                *([("eval", str(eval_path))] if eval_path else []),
                *[(f"version {n}", v) for n, v in versions().items()],
            ]
        ),
    )
    doc.add(
        Heading("Setup"),
        KeyValues(
            [
                ("space", f"{SPACE_ID}: {sp.size()} architectures (log10 {sp.log10_size():.4f})"),
                *[
                    ("FLOPs convention", f"{c.name}: {c.description}")
                    for c in map(get_convention, used)
                ],
                (
                    "discretisation",
                    f"weight >= {threshold:g} keeps a candidate; an empty layer keeps its "
                    "largest; softmax (DARTS) gates keep the argmax; fusion = argmax",
                ),
            ]
        ),
    )
    for k, s in enumerate(sources, 1):
        source_section(doc, k, s, threshold)
    if len(sources) > 1:
        frequency_section(doc, sources)
    if compare is not None:
        diff_section(doc, sources[0], compare)
    if eval_data is not None:
        eval_section(doc, Path(eval_path or ""), eval_data)
    reference_section(doc, sources, eval_data)
    return doc


def write_report(
    inputs: Sequence[str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    *,
    resolution: tuple[int, int] | None = None,
    compare: str | os.PathLike[str] | None = None,
    eval_path: str | os.PathLike[str] | None = None,
    threshold: float | None = None,
    title: str | None = None,
    command: str | None = None,
    step: int | None = None,
) -> ReportFiles:
    """Write ``report.html`` (self-contained) and ``report.md`` (+ ``img/``) into ``out_dir``.

    Args:
        inputs: run directories and/or spec files.
        out_dir: the output directory (created).
        resolution: (height, width) for runs that do not say their own.
        compare: a spec or run to diff the first input against.
        eval_path: a JSON object of pose results (``archtools eval --format json``).
        threshold: the discretisation threshold (given: a run's architecture is its trace's
            step, unfitted, instead of its ``final_spec.json``; :func:`.sources.run_architecture`).
        title: the report's title.
        command: the command line, for the provenance.
        step: a trace step as a run's architecture instead of its ``final_spec.json``.

    Returns:
        The paths written.
    """
    def load(p: str | os.PathLike[str]) -> Source:
        return load_source(p, resolution=resolution, threshold=threshold, step=step)

    sources = [load(p) for p in inputs]
    cmp = load(compare) if compare else None
    doc = build_report(
        sources,
        compare=cmp,
        eval_path=Path(eval_path) if eval_path else None,
        threshold=DEFAULT_THRESHOLD if threshold is None else threshold,
        title=title,
        command=command,
    )
    out = Path(out_dir)
    ensure_dir(out)
    md, images = render_markdown(doc, IMAGE_DIR)
    written = []
    for rel, data in images.items():
        atomic_write_bytes(out / rel, data)
        written.append(out / rel)
    atomic_write_text(out / MD_NAME, md)
    atomic_write_text(out / HTML_NAME, render_html(doc))
    return ReportFiles(out / HTML_NAME, out / MD_NAME, written)

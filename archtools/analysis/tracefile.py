"""Reading one trace file (SPEC section 8), CSV or Parquet, in one pass, keeping its good rows.

A gate table (``gates.csv`` / ``gates.parquet``) and a scalar log (``scalars.csv`` /
``scalars.parquet``) are read into tidy pandas DataFrames with compact dtypes (``step``/``epoch``
int32, ``layer`` int8, ``candidate`` categorical over the 19 candidate and 4 fusion names,
floats float32 in the gate table).

A file cut off mid-write or garbled part-way keeps every good row: a row that has the wrong
number of fields, holds NUL bytes, does not parse, or names a negative step, an impossible layer,
an unknown candidate or a weight outside [0, 1] is skipped, and the skipped rows are counted per
cause in one :class:`TraceDamage` warning per file (rows skipped, the causes, the first bad line,
the steps touched), never raised. A missing column, a file that is not a regular file, an
unreadable file or a file with no good row at all is bad input (:class:`ArchtoolsError` naming
the file and the columns).

Example:
    >>> import tempfile, pathlib, warnings
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "gates.csv"
    >>> _ = p.write_text("step,epoch,layer,candidate,alpha,weight,eps\\n"
    ...                  "0,0,0,skip,1.0,0.9,0.1\\n1,0,0,skip,0.9,-7.5,0.1\\n"
    ...                  "2,0,0,skip,0.9,0.8,0.1\\n3,0,0,sk")
    >>> with warnings.catch_warnings(record=True) as w:
    ...     warnings.simplefilter("always")
    ...     df, damage = read_gates(p)
    >>> list(df["step"]), df["candidate"].dtype.name, damage[0].rows, damage[0].steps
    ([0, 2], 'category', 2, (1, 3))
    >>> damage[0].causes
    {'last line not terminated: cut off': 1, 'weight outside [0, 1] or not finite': 1}
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from archtools.errors import ArchtoolsError
from archtools.io import check_regular_file
from archtools.space.candidates import CANDIDATE_NAMES, FUSION_NAMES, NUM_CANDIDATES
from archtools.space.macro import FUSION_LAYER_INDEX
from archtools.traceformat import GATE_COLUMNS, SCALAR_COLUMNS

GATE_LABELS: Final[tuple[str, ...]] = CANDIDATE_NAMES + FUSION_NAMES
"""Categories of the ``candidate`` column: the 19 candidates, then the 4 fusions."""
GATE_DTYPE: Final = pd.CategoricalDtype(list(GATE_LABELS))
"""The dtype of the ``candidate`` column."""

_GATE_TYPES: Final[dict[str, pa.DataType]] = {
    # the narrow types of the tidy frame, parsed directly; a value out of their range sends
    # the file down the salvage path, which parses int64 and lets the row checks judge it
    "step": pa.int32(),
    "epoch": pa.int32(),
    "layer": pa.int8(),
    "candidate": pa.dictionary(pa.int32(), pa.string()),
    "alpha": pa.float32(),
    "weight": pa.float32(),
    "eps": pa.float32(),
}
_INT_RE: Final = r"^\s*[-+]?\d+\s*$"
_STEP_RE: Final = r"^\s*\d{1,18}\s*$"  # a step number that fits int64, for the report
_FLOAT_RE: Final = r"^\s*[-+]?((\d+\.?\d*|\.\d+)([eE][-+]?\d+)?|nan|inf|infinity)\s*$"


class TraceDamage(UserWarning):
    """The rows of a trace file that could not be used, counted per cause.

    Attributes:
        file: the file.
        rows: data rows skipped (every good row before and after them is kept).
        steps: the steps those rows belonged to, where they could be read (sorted).
        line: the first bad line (1-based, the header is line 1), or None when unknown
            (Parquet row groups, an incomplete last step).
        reason: what was wrong: the causes and their counts, in one line.
        causes: rows skipped per cause (:data:`CAUSES` names them), in the order found.
    """

    def __init__(
        self,
        file: str,
        rows: int,
        steps: tuple[int, ...],
        line: int | None,
        reason: str,
        causes: dict[str, int] | None = None,
    ) -> None:
        self.file, self.rows, self.steps, self.line, self.reason = file, rows, steps, line, reason
        self.causes = dict(causes or {})
        super().__init__(self.message())

    def message(self) -> str:
        """One line: file, rows skipped per cause, the first bad line, the steps touched."""
        at = f"; first at line {self.line}" if self.line is not None else ""
        st = _steps_text(self.steps)
        return f"{self.file}: {self.rows} row(s) skipped ({self.reason}){at}{st}"

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {
            "file": self.file,
            "rows": self.rows,
            "steps": list(self.steps),
            "line": self.line,
            "reason": self.reason,
            "causes": dict(self.causes),
        }


CAUSES: Final = {
    "fields": "wrong number of fields",
    "nul": "NUL bytes",
    "cut": "last line not terminated: cut off",
    "parse": "a value that does not parse",
    "missing": "missing value",
    "step": "step or epoch not a non-negative integer",
    "layer": "layer out of range 0..16",
    "candidate": "unknown candidate name",
    "belong": "candidate does not belong to its layer",
    "weight": "weight outside [0, 1] or not finite",
    "group": "unreadable Parquet row group",
}
"""The causes of a skipped row: key -> what the damage report says."""


class _Faults:
    """The rows skipped from one file: counts per cause, first line, steps touched."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.notes: dict[str, str] = {}  # cause -> the first example, for the message
        self.lines: list[int] = []
        self.steps: set[int] = set()

    def add(self, cause: str, n: int, lines: Any = (), steps: Any = (), note: str = "") -> None:
        if n <= 0:
            return
        self.counts[cause] = self.counts.get(cause, 0) + n
        if note and cause not in self.notes:
            self.notes[cause] = note
        self.lines += [int(x) for x in lines[:1]] if len(lines) else []
        self.steps |= {int(v) for v in steps}

    @property
    def rows(self) -> int:
        return sum(self.counts.values())

    def damage(self, path: Path) -> list[TraceDamage]:
        if not self.rows:
            return []
        reason = ", ".join(
            f"{CAUSES[c]}: {n}" + (f" ({self.notes[c]})" if c in self.notes else "")
            for c, n in self.counts.items()
        )
        line = min(self.lines) if self.lines else None
        return [TraceDamage(str(path), self.rows, tuple(sorted(self.steps)), line, reason,
                            {CAUSES[c]: n for c, n in self.counts.items()})]


def _steps_text(steps: tuple[int, ...]) -> str:
    if not steps:
        return ""
    if len(steps) <= 4:
        return "; steps " + ", ".join(map(str, steps))
    return f"; {len(steps)} steps {steps[0]}..{steps[-1]}"


def _error(path: Path, message: str) -> ArchtoolsError:
    return ArchtoolsError(message, where=str(path))


def _check_columns(path: Path, names: list[str], required: tuple[str, ...]) -> None:
    missing = [c for c in required if c not in names]
    if missing:
        raise _error(
            path,
            f"missing column(s) {', '.join(missing)} (has: {', '.join(names) or 'none'}; "
            f"expected {', '.join(required)})",
        )


def _csv_header(path: Path) -> list[str]:
    try:
        with path.open("rb") as fh:
            first = fh.readline(1 << 16)
    except OSError as exc:
        raise _error(path, f"cannot read trace: {exc.strerror or exc}") from None
    if not first.strip():
        raise _error(path, "empty trace file (no header line)")
    return [c.strip().strip('"').strip() for c in first.decode("latin-1").rstrip("\r\n").split(",")]


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as fh:
        fh.seek(0, os.SEEK_END)
        if fh.tell() == 0:
            return False
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b"\n"


@dataclass
class _Read:
    """The rows read from a file (``lines[i]``: the line of row i, None for Parquet)."""

    table: pa.Table
    lines: np.ndarray | None
    faults: _Faults


def _keep(got: _Read, keep: np.ndarray) -> _Read:
    """Only the rows where ``keep`` is true."""
    if bool(keep.all()):
        return got
    lines = got.lines[keep] if got.lines is not None else None
    return _Read(got.table.filter(pa.array(keep)), lines, got.faults)


def _drop(got: _Read, bad: np.ndarray, cause: str, note: str = "") -> _Read:
    """Count the rows where ``bad`` is true under ``cause`` and drop them."""
    if not bad.any():
        return got
    lines = got.lines[bad] if got.lines is not None else ()
    steps = _int_values(got.table.column("step").filter(pa.array(bad)))
    got.faults.add(cause, int(bad.sum()), lines, steps, note)
    return _keep(got, ~bad)


def _read_csv(
    path: Path, types: dict[str, pa.DataType], columns: list[str], header: list[str]
) -> _Read:
    """Read a CSV file in one pass when it is sound, else salvage every good row."""
    opts = pacsv.ConvertOptions(column_types=types, include_columns=columns)
    try:
        table = pacsv.read_csv(path, convert_options=opts, parse_options=pacsv.ParseOptions())
    except (pa.ArrowInvalid, pa.ArrowTypeError, UnicodeDecodeError):
        got = _salvage_csv(path, types, columns, header)
    else:
        got = _Read(table, np.arange(table.num_rows, dtype=np.int64) + 2, _Faults())
        for c in columns:  # NUL bytes inside a text field parse, but are damage
            if pa.types.is_dictionary(types[c]):
                text = pc.cast(table.column(c), pa.string())
                got = _drop(got, _nul(text), "nul")
    n = got.table.num_rows
    if n and got.lines is not None and not _ends_with_newline(path):
        # the last line was cut off mid-write: its last value may be a prefix of the real one
        last = np.zeros(n, dtype=bool)
        last[-1] = got.lines[-1] == _last_line(path)
        got = _drop(got, last, "cut")
    return got


def _last_line(path: Path) -> int:
    """1-based number of the file's last line (one past its newlines)."""
    count = 0
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            count += block.count(b"\n")
    return count + 1


def _nul(col: pa.ChunkedArray) -> np.ndarray:
    m = pc.match_substring(col, "\x00")
    return np.asarray(pc.fill_null(m, False).to_numpy(zero_copy_only=False), dtype=bool)


def _salvage_csv(
    path: Path, types: dict[str, pa.DataType], columns: list[str], header: list[str]
) -> _Read:
    """The slow path for a damaged CSV: every field as text, bad rows counted and dropped."""
    faults = _Faults()
    skipped: list[tuple[int, str, list[int], str]] = []
    at = header.index("step") if "step" in header else -1

    def on_invalid(row: Any) -> str:
        # single-threaded reads number the rows (1-based lines, the header is line 1)
        number = int(row.number) if row.number is not None else 0
        text = str(row.text)
        fields = text.split(",")
        ok = 0 <= at < len(fields) and fields[at].strip().isdigit() and len(fields[at]) < 19
        cause = "nul" if "\x00" in text else "fields"
        note = f"{row.actual_columns} instead of {row.expected_columns}"
        skipped.append((number, cause, [int(fields[at])] if ok else [], note * (cause == "fields")))
        return "skip"

    raw = pacsv.read_csv(
        path,
        read_options=pacsv.ReadOptions(use_threads=False, encoding="latin-1"),
        parse_options=pacsv.ParseOptions(invalid_row_handler=on_invalid),
        convert_options=pacsv.ConvertOptions(
            column_types={c: pa.string() for c in columns},
            include_columns=columns,
            strings_can_be_null=True,
        ),
    )
    n = raw.num_rows
    lines = np.arange(n, dtype=np.int64) + 2  # row i is on line i + 2 + rows skipped before it
    for number, _, _, _ in sorted(skipped):
        lines[lines >= number] += 1
    cut = _last_line(path) if not _ends_with_newline(path) else -1
    for number, cause, step, note in skipped:
        faults.add("cut" if number == cut else cause, 1, [number], step, note)
    got = _Read(raw, lines, faults)
    nul = np.zeros(n, dtype=bool)
    for name in columns:
        nul |= _nul(raw.column(name))
    got = _drop(got, nul, "nul")
    for name in columns:
        col = got.table.column(name)
        missing = np.asarray(col.is_null().to_numpy(zero_copy_only=False), dtype=bool)
        got = _drop(got, missing, "missing", f"column {name!r}")
        if pa.types.is_dictionary(types[name]) or pa.types.is_string(types[name]):
            continue
        col = got.table.column(name)
        pattern = _INT_RE if pa.types.is_integer(types[name]) else _FLOAT_RE
        ok = pc.fill_null(pc.match_substring_regex(col, pattern, ignore_case=True), False)
        bad = ~np.asarray(ok.to_numpy(zero_copy_only=False), dtype=bool)
        got = _drop(got, bad, "parse", _sample(got.table, bad, name))
    good = got.table
    table = pa.table(
        {
            c: pc.utf8_trim_whitespace(good.column(c))
            if pa.types.is_dictionary(types[c])
            else pc.cast(pc.utf8_trim_whitespace(good.column(c)), _wide(types[c]))
            for c in columns
        }
    )
    return _Read(table, got.lines, faults)


def _wide(t: pa.DataType) -> pa.DataType:
    return pa.int64() if pa.types.is_integer(t) else t


def _sample(table: pa.Table, bad: np.ndarray, name: str) -> str:
    """The first bad value of a column, for the message."""
    if not bad.any():
        return ""
    v = table.column(name)[int(np.argmax(bad))].as_py()
    return f"column {name!r}: {str(v)[:30]!r}"


def _int_values(col: pa.ChunkedArray) -> tuple[int, ...]:
    """The distinct integers of a column (text or integer), sorted; unparsable ones skipped."""
    if pa.types.is_string(col.type):
        col = pc.utf8_trim_whitespace(col)
        col = pc.filter(col, pc.fill_null(pc.match_substring_regex(col, _STEP_RE), False))
        col = pc.cast(col, pa.int64())
    elif not pa.types.is_integer(col.type):
        return ()
    vals = pc.unique(col.drop_null()).to_numpy(zero_copy_only=False)
    return tuple(sorted(int(v) for v in vals))


def _read_parquet(path: Path, required: tuple[str, ...], only_required: bool) -> _Read:
    """Read a Parquet file, row group by row group where one is damaged (skipping it)."""
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise _error(
            path,
            f"not a readable Parquet file ({str(exc).splitlines()[0]}); a Parquet file cut off "
            "before its footer cannot be recovered (a CSV trace can)",
        ) from None
    names = pf.schema_arrow.names
    _check_columns(path, names, required)
    columns = [c for c in names if c in required] if only_required else names
    faults = _Faults()
    try:  # one pass, every row group and column in parallel
        return _Read(pf.read(columns=columns), None, faults)
    except (pa.ArrowException, OSError, ValueError):
        pass  # a damaged row group: read them one by one to find it
    meta = pf.metadata
    parts: list[pa.Table] = []
    for g in range(meta.num_row_groups):
        try:
            parts.append(pf.read_row_group(g, columns=columns))
        except (pa.ArrowException, OSError, ValueError) as exc:
            why = f"row group {g} of {meta.num_row_groups}: {str(exc).splitlines()[0][:60]}"
            steps = _group_steps(meta, names.index("step"), g)
            faults.add("group", meta.row_group(g).num_rows, (), steps, why)
    table = pa.concat_tables(parts) if parts else pf.schema_arrow.empty_table().select(columns)
    return _Read(table, None, faults)


def _group_steps(meta: Any, col: int, g: int) -> tuple[int, ...]:
    """Step range of a lost row group, from the Parquet statistics (when written)."""
    st = meta.row_group(g).column(col).statistics
    if st is None or not st.has_min_max:
        return ()
    return (int(st.min), int(st.max)) if st.min != st.max else (int(st.min),)


def _candidate_codes(col: pa.ChunkedArray) -> tuple[np.ndarray, np.ndarray]:
    """(int8 codes into GATE_LABELS, unknown-name mask) of a string or dictionary column."""
    lookup = {n: i for i, n in enumerate(GATE_LABELS)}
    codes = []
    for chunk in col.chunks:
        if not pa.types.is_dictionary(chunk.type):
            chunk = pc.dictionary_encode(pc.cast(chunk, pa.string()))
        words = [str(w).strip() for w in chunk.dictionary.to_pylist()]
        table = np.array([lookup.get(w, -1) for w in words] + [-1], dtype=np.int8)
        ind = chunk.indices
        ind = ind.fill_null(len(words)) if ind.null_count else ind
        codes.append(table[ind.to_numpy(zero_copy_only=False)])
    c = np.concatenate(codes) if codes else np.zeros(0, np.int8)
    return c, c < 0


def _numpy(table: pa.Table, name: str, dtype: Any) -> np.ndarray:
    """A column as a numpy array of ``dtype`` (nulls as NaN in float columns)."""
    col = table.column(name)
    if col.null_count and pa.types.is_floating(col.type):
        col = pc.fill_null(col, np.nan)
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype)


def _ints(table: pa.Table, name: str, target: pa.DataType) -> tuple[np.ndarray, np.ndarray]:
    """(values in the narrow ``target`` type, out-of-range mask); nulls count as out of range."""
    col = table.column(name)
    try:
        if col.null_count:
            raise pa.ArrowInvalid("nulls")
        values = pc.cast(col, target).to_numpy(zero_copy_only=False)
        return values, values < 0
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        wide = np.nan_to_num(_numpy(table, name, np.float64), nan=-1.0)
        info = np.iinfo(target.to_pandas_dtype())
        bad = (wide < 0) | (wide > info.max) | (wide != np.floor(wide))
        return np.where(bad, 0, wide).astype(target.to_pandas_dtype()), bad


def _gate_checks(table: pa.Table) -> list[tuple[np.ndarray, str, str]]:
    """(bad-row mask, cause, column for the example) of every row check, in order."""
    n = table.num_rows
    nulls = np.zeros(n, dtype=bool)
    for c in GATE_COLUMNS:  # a null weight ("nan" reads as null) is a weight fault, below
        if c != "weight" and table.column(c).null_count:
            nulls |= table.column(c).is_null().to_numpy(zero_copy_only=False)
    _, bad_step = _ints(table, "step", pa.int32())
    _, bad_epoch = _ints(table, "epoch", pa.int32())
    layer, bad_layer = _ints(table, "layer", pa.int8())
    codes, unknown = _candidate_codes(table.column("candidate"))
    weight = _numpy(table, "weight", np.float64)
    with np.errstate(invalid="ignore"):
        bad_weight = ~np.isfinite(weight) | (weight < 0) | (weight > 1)
    return [
        (nulls, "missing", ""),
        (bad_step | bad_epoch, "step", "step"),
        (bad_layer | (layer > FUSION_LAYER_INDEX), "layer", "layer"),
        (unknown, "candidate", "candidate"),
        ((layer == FUSION_LAYER_INDEX) != (codes >= NUM_CANDIDATES), "belong", "candidate"),
        (bad_weight, "weight", "weight"),
    ]


def _apply(got: _Read, checks: list[tuple[np.ndarray, str, str]]) -> _Read:
    """Count each bad row under the first check it fails, and keep the others."""
    taken = np.zeros(got.table.num_rows, dtype=bool)
    for mask, cause, column in checks:
        m = mask & ~taken
        if m.any():
            lines = got.lines[m] if got.lines is not None else ()
            steps = _int_values(got.table.column("step").filter(pa.array(m)))
            note = _sample(got.table, m, column) if column else ""
            got.faults.add(cause, int(m.sum()), lines, steps, note)
            taken |= m
    return _keep(got, ~taken)


def _gate_frame(table: pa.Table) -> pd.DataFrame:
    """The tidy frame of rows that passed :func:`_gate_checks`."""
    codes, _ = _candidate_codes(table.column("candidate"))
    return pd.DataFrame(
        {
            "step": _ints(table, "step", pa.int32())[0],
            "epoch": _ints(table, "epoch", pa.int32())[0],
            "layer": _ints(table, "layer", pa.int8())[0],
            "candidate": pd.Categorical.from_codes(codes, dtype=GATE_DTYPE),
            "alpha": _numpy(table, "alpha", np.float32),
            "weight": _numpy(table, "weight", np.float32),
            "eps": _numpy(table, "eps", np.float32),
        },
        copy=False,
    )


def _file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq"):
        return "parquet"
    if suffix == ".csv":
        return "csv"
    raise _error(path, f"unknown trace file type {suffix!r} (expected .csv or .parquet)")


def _open(path: str | os.PathLike[str]) -> tuple[Path, str]:
    p = Path(path)
    check_regular_file(p, "trace")  # a FIFO or a device is refused before anything opens it
    return p, _file_kind(p)


def _report(damage: list[TraceDamage]) -> list[TraceDamage]:
    for d in damage:
        warnings.warn(d, stacklevel=3)
    return damage


def read_gates(path: str | os.PathLike[str]) -> tuple[pd.DataFrame, list[TraceDamage]]:
    """Read a long gate table (CSV or Parquet), keeping every good row.

    A bad row is skipped and counted under its cause (:data:`CAUSES`: wrong field count, NUL
    bytes, a value that does not parse, step, layer, candidate or weight out of range, a cut-off
    last line, an unreadable Parquet row group); the rows before and after it are kept.

    Args:
        path: ``gates.csv`` or ``gates.parquet``.

    Returns:
        The tidy frame (the columns of :data:`GATE_COLUMNS`, compact dtypes) and the damage
        found (at most one :class:`TraceDamage`, with the counts), also issued as a warning.

    Raises:
        ArchtoolsError: missing file or columns, not a regular file, unreadable Parquet, no good
            row at all.
    """
    p, kind = _open(path)
    if kind == "csv":
        header = _csv_header(p)
        _check_columns(p, header, GATE_COLUMNS)
        got = _read_csv(p, _GATE_TYPES, list(GATE_COLUMNS), header)
    else:
        got = _read_parquet(p, GATE_COLUMNS, True)
    got = _apply(got, _gate_checks(got.table))
    df = _gate_frame(got.table)
    damage = got.faults.damage(p)
    if df.empty:
        raise _error(p, "no readable gate rows" + (f": {damage[0].reason}" if damage else ""))
    return df, _report(damage)


def read_scalars(path: str | os.PathLike[str]) -> tuple[pd.DataFrame, list[TraceDamage]]:
    """Read the scalar log (CSV or Parquet), keeping every good row (as :func:`read_gates`).

    All columns are kept (learning rates too); ``step`` and ``epoch`` become int32, the rest
    float64.

    Raises:
        ArchtoolsError: missing file or one of :data:`SCALAR_COLUMNS`, no good row at all.
    """
    p, kind = _open(path)
    if kind == "csv":
        header = [c for c in _csv_header(p) if c]
        _check_columns(p, header, SCALAR_COLUMNS)
        types = {c: pa.int64() if c in ("step", "epoch") else pa.float64() for c in header}
        got = _read_csv(p, types, header, header)
    else:
        got = _read_parquet(p, SCALAR_COLUMNS, False)
    t = got.table
    nulls = t.column("step").is_null().to_numpy(zero_copy_only=False) | t.column(
        "epoch"
    ).is_null().to_numpy(zero_copy_only=False)
    _, bad_step = _ints(t, "step", pa.int32())
    _, bad_epoch = _ints(t, "epoch", pa.int32())
    got = _apply(got, [(np.asarray(nulls, bool), "missing", ""),
                       (bad_step | bad_epoch, "step", "step")])
    df = pd.DataFrame({c: _numpy(got.table, c, np.float64) for c in got.table.column_names})
    df = df.astype({"step": np.int32, "epoch": np.int32}).reset_index(drop=True)
    damage = got.faults.damage(p)
    if df.empty:
        raise _error(p, "no readable scalar rows" + (f": {damage[0].reason}" if damage else ""))
    return df, _report(damage)


def find_file(run_dir: Path, stem: str) -> Path | None:
    """``stem.parquet`` or ``stem.csv`` in ``run_dir`` (Parquet preferred when both exist)."""
    for ext in (".parquet", ".csv"):
        p = run_dir / f"{stem}{ext}"
        if p.exists():  # not only regular files: the readers refuse the others by name
            return p
    return None

"""File I/O of every command: atomic writes to checked targets and bounded reads of regular files.

Writing: :func:`atomic_open` (and :func:`atomic_write_text`, :func:`atomic_write_bytes`) write a
temporary file beside the target and rename it over the target, so nothing is left half-written.
The target is checked first (:func:`output_target`): a new path or a regular file is written, a
symlink is followed to the file it names (never replaced by the rename), and anything else (a
directory, a FIFO, a device node, a socket) is refused with an
:class:`~archtools.errors.ArchtoolsError`; ``-`` writes to stdout. A write that fails names the
target, never the temporary file.

Reading: :func:`read_text_file` and :func:`read_file_bytes` read only regular files (a FIFO or a
device is refused before it is opened, and opened non-blocking in case it was swapped in since),
up to a size cap (:func:`max_read_bytes`); :func:`check_regular_file` is the same check for files
that another library opens (trace tables).

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> atomic_write_text(d / "a.txt", "hello")
    >>> read_text_file(d / "a.txt")
    'hello'
    >>> try:
    ...     atomic_write_text(d, "x")
    ... except ArchtoolsError as err:
    ...     print(err.message[:60])
    not a regular file (a directory): refusing to replace it (wr
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import stat
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Final

from archtools.errors import ArchtoolsError, ArchtoolsFailure

STDOUT: Final = "-"
"""The output path that means stdout."""
MAX_READ_BYTES_ENV: Final = "ARCHTOOLS_MAX_SPEC_BYTES"
"""Environment variable overriding :data:`DEFAULT_MAX_READ_BYTES` (a byte count)."""
DEFAULT_MAX_READ_BYTES: Final = 64 << 20
"""Largest spec or config file read (64 MiB); a spec is about 1 KiB."""

_BAD_INPUT_ERRNOS: Final = frozenset({errno.EACCES, errno.EPERM, errno.EROFS})


def _kind(mode: int) -> str:
    """What a non-regular file is, for a message."""
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a plain file"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def _write_error(target: Path, exc: OSError) -> Exception:
    """A failed write as one line naming the target: bad input (2) or a failure (1)."""
    if exc.errno in _BAD_INPUT_ERRNOS:
        return ArchtoolsError(f"cannot write: {_why(exc)}", where=str(target))
    return ArchtoolsFailure(f"{target}: cannot write: {_why(exc)}")


def ensure_dir(path: str | os.PathLike[str]) -> Path:
    """Create an output directory (and its parents); an existing file there is refused.

    Example:
        >>> import tempfile, pathlib
        >>> f = pathlib.Path(tempfile.mkdtemp()) / "f"
        >>> _ = f.write_text("x")
        >>> try:
        ...     ensure_dir(f)
        ... except ArchtoolsError as err:
        ...     print(err.message)
        not a directory (a file of that name exists)
    """
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ArchtoolsError("not a directory (a file of that name exists)", where=str(p)) from None
    except NotADirectoryError:
        raise ArchtoolsError("cannot create: a parent is not a directory", where=str(p)) from None
    except OSError as exc:
        raise _write_error(p, exc) from None
    return p


def output_target(path: str | os.PathLike[str]) -> Path:
    """The file a write to ``path`` replaces: ``path``, or the file its symlink names.

    Raises:
        ArchtoolsError: ``path`` (or its symlink's target) exists and is not a regular file,
            or is a symlink whose target's directory does not exist.
    """
    p = Path(path)
    if p.is_symlink():
        real = Path(os.path.realpath(p))
        if not real.parent.is_dir():
            raise ArchtoolsError(
                f"symlink to {real}, whose directory does not exist", where=str(p)
            )
        p = real
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return p  # a new path
    except NotADirectoryError:
        raise ArchtoolsError("cannot write: a parent is not a directory", where=str(p)) from None
    except OSError as exc:
        raise ArchtoolsError(f"cannot write: {_why(exc)}", where=str(path)) from None
    if not stat.S_ISREG(st.st_mode):
        raise ArchtoolsError(
            f"not a regular file ({_kind(st.st_mode)}): refusing to replace it "
            f"(write to a new path, a regular file or '{STDOUT}' for stdout)",
            where=str(path),
        )
    return p


@contextlib.contextmanager
def _stdout(mode: str) -> Iterator[IO[Any]]:
    fh: IO[Any] = sys.stdout.buffer if "b" in mode else sys.stdout
    yield fh
    fh.flush()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """Open a temporary file beside the target; on success rename it over the target.

    The target is :func:`output_target` of ``path`` (a symlink's file, never the link). On an
    exception the temporary file is removed and the target is left untouched; an OS error of
    the write names the target. ``path`` ``-`` yields stdout.

    Args:
        path: the final destination, or ``-``.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        **kwargs: passed to :func:`open` (e.g. ``encoding``).

    Yields:
        The open temporary file (or stdout).

    Raises:
        ArchtoolsError: a target that is not a regular file; permission denied (exit 2).
        ArchtoolsFailure: the write failed (e.g. no space left on the device; exit 1).
    """
    if str(path) == STDOUT:
        with _stdout(mode) as out:
            yield out
        return
    target = output_target(path)
    ensure_dir(target.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:  # it names the temporary file, which the user never asked for
        raise _write_error(target, exc) from None
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, mode, **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except OSError as exc:
        _remove(tmp)
        if exc.filename in (None, tmp, str(target)):  # ours, not an error of the caller's code
            raise _write_error(target, exc) from None
        raise
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def max_read_bytes() -> int:
    """The size cap of :func:`read_text_file`: ``$ARCHTOOLS_MAX_SPEC_BYTES``, else 64 MiB."""
    raw = os.environ.get(MAX_READ_BYTES_ENV)
    if raw is None:
        return DEFAULT_MAX_READ_BYTES
    if not raw.strip().isascii() or not raw.strip().isdigit():
        raise ArchtoolsError(f"expected a byte count, got {raw!r}", where=MAX_READ_BYTES_ENV)
    return int(raw)


def check_regular_file(path: str | os.PathLike[str], what: str = "file") -> os.stat_result:
    """``os.stat`` of ``path``, refusing anything but an existing regular file.

    Raises:
        ArchtoolsError: not found, a directory, a FIFO, a device, unreadable.
    """
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ArchtoolsError(f"cannot read {what}: file not found", where=str(p)) from None
    except OSError as exc:
        raise ArchtoolsError(f"cannot read {what}: {_why(exc)}", where=str(p)) from None
    if stat.S_ISDIR(st.st_mode):
        raise ArchtoolsError(f"cannot read {what}: is a directory", where=str(p))
    if not stat.S_ISREG(st.st_mode):
        raise ArchtoolsError(
            f"cannot read {what}: not a regular file ({_kind(st.st_mode)})", where=str(p)
        )
    return st


def read_file_bytes(
    path: str | os.PathLike[str], what: str = "file", limit: int | None = None
) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes (default :func:`max_read_bytes`).

    Raises:
        ArchtoolsError: not a regular file (checked before opening), larger than the cap,
            unreadable; the message names the file.
    """
    p = Path(path)
    cap = max_read_bytes() if limit is None else limit
    too_big = f"cannot read {what}: larger than {cap:,} bytes (the cap; {MAX_READ_BYTES_ENV})"
    st = check_regular_file(p, what)
    if st.st_size > cap:
        raise ArchtoolsError(too_big, where=str(p))
    try:
        # non-blocking: a FIFO swapped in since the check must not block the open
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ArchtoolsError(f"cannot read {what}: {_why(exc)}", where=str(p)) from None
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ArchtoolsError(f"cannot read {what}: not a regular file", where=str(p))
        try:
            data = fh.read(cap + 1)
        except OSError as exc:
            raise ArchtoolsError(f"cannot read {what}: {_why(exc)}", where=str(p)) from None
    if len(data) > cap:
        raise ArchtoolsError(too_big, where=str(p))
    return data


def decode_utf8(data: bytes, where: str, what: str = "file") -> str:
    """UTF-8 text; a bad byte is named by its offset and value.

    Example:
        >>> decode_utf8(b"ab\\xffc", "a.json", "spec")
        Traceback (most recent call last):
        ...
        archtools.errors.ArchtoolsError: a.json: cannot read spec: not UTF-8 (byte 0xff at offset 2)
    """
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ArchtoolsError(
            f"cannot read {what}: not UTF-8 (byte 0x{data[exc.start]:02x} at offset {exc.start})",
            where=where,
        ) from None


def read_text_file(
    path: str | os.PathLike[str], what: str = "file", limit: int | None = None
) -> str:
    """:func:`read_file_bytes` decoded as UTF-8 (:func:`decode_utf8`)."""
    return decode_utf8(read_file_bytes(path, what, limit), str(path), what)


MAX_JSON_DEPTH: Final = 64
"""Deepest nesting of arrays and objects read (a spec needs 3; ``meta`` is free-form)."""
MAX_INT_DIGITS: Final = 64
"""Most digits of an integer read from JSON."""
_INT_CAP: Final = 10**MAX_INT_DIGITS


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d: dict[str, Any] = {}
    for k, v in pairs:
        if k in d:
            raise ArchtoolsError(f"duplicate key {k!r} in a JSON object")
        d[k] = v
    return d


def _no_constant(name: str) -> Any:
    raise ArchtoolsError(f"{name} is not valid JSON")


def _bounded_int(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise ArchtoolsError(f"integer with {digits} digits (at most {MAX_INT_DIGITS} read)")
    return int(text)


def _too_deep() -> str:
    return f"nesting deeper than {MAX_JSON_DEPTH} levels"


def _digits(value: int) -> int:
    """Decimal digits of a (huge) integer without ``str()`` (which refuses over 4300 digits)."""
    v = abs(value)
    d = int((v.bit_length() - 1) * 0.30102999566398) + 1  # log10(2)
    return d + 1 if v >= 10**d else d


def loads_json(text: str, source: str | None = None, *, constants: bool = False) -> Any:
    """Strict, bounded JSON: one line naming ``source`` (and line:column) for every fault.

    Refused besides malformed JSON: duplicate keys, ``NaN``/``Infinity`` (unless
    ``constants``: annotation readers take them and name the entry that must be finite),
    integers of more than :data:`MAX_INT_DIGITS` digits and nesting deeper than
    :data:`MAX_JSON_DEPTH`.

    Example:
        >>> loads_json('{"a": [1, 2]}')
        {'a': [1, 2]}
        >>> try:
        ...     loads_json("[" * 100 + "]" * 100, "a.json")
        ... except ArchtoolsError as err:
        ...     print(err.where, "|", err.message)
        a.json: $[0][0][0][0][0][0][0][0][0]...[0] | nesting deeper than 64 levels
    """
    try:
        obj = json.loads(
            text,
            object_pairs_hook=_no_duplicate_keys,
            parse_constant=float if constants else _no_constant,
            parse_int=_bounded_int,
        )
    except json.JSONDecodeError as exc:
        at = f"{exc.lineno}:{exc.colno}"
        where = f"{source}:{at}" if source else f"line {at}"
        what = "empty document" if not text.strip() else exc.msg
        raise ArchtoolsError(f"invalid JSON: {what}", where=where) from None
    except ArchtoolsError as exc:
        raise ArchtoolsError(f"invalid JSON: {exc.message}", where=source) from None
    except RecursionError:
        raise ArchtoolsError(f"invalid JSON: {_too_deep()}", where=source) from None
    check_json_limits(obj, source)
    return obj


def check_json_limits(obj: Any, where: str | None = None) -> None:
    """Refuse a decoded value nested deeper than :data:`MAX_JSON_DEPTH` or with huge integers.

    Iterative (no recursion), so any depth is checked safely; the error names the JSON path.

    Example:
        >>> check_json_limits({"meta": {"n": 10**70}}, "a.json")
        Traceback (most recent call last):
        ...
        archtools.errors.ArchtoolsError: a.json: $.meta.n: integer with 71 digits (at most 64 read)
    """
    stack: list[tuple[Any, str, int]] = [(obj, "$", 0)]
    while stack:
        value, path, depth = stack.pop()
        if isinstance(value, dict | list | tuple):
            if depth >= MAX_JSON_DEPTH:
                raise ArchtoolsError(_too_deep(), where=_at(where, path))
            items = value.items() if isinstance(value, dict) else enumerate(value)
            for k, v in items:
                p = f"{path}[{k}]" if isinstance(value, list | tuple) else path + _key(k)
                stack.append((v, p, depth + 1))
        elif isinstance(value, int) and abs(value) >= _INT_CAP:
            raise ArchtoolsError(
                f"integer with {_digits(value)} digits (at most {MAX_INT_DIGITS} read)",
                where=_at(where, path),
            )


def _key(k: Any) -> str:
    """A key's step of a JSON path: ``.name``, or ``["any text"]`` (escaped, one line)."""
    k = str(k)
    return f".{k}" if k.isidentifier() else f"[{json.dumps(k, ensure_ascii=False)}]"


def _at(where: str | None, path: str) -> str:
    if len(path) > 40:  # its start and its last step
        cut = max(path.rfind("[", 0, 30), path.rfind(".", 0, 30))
        last = max(path.rfind("["), path.rfind("."))
        path = path[:cut] + "..." + path[last:]
    short = path
    return f"{where}: {short}" if where else short

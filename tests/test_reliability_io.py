"""Reliability of the CLI's files and streams (issue 20, findings 1, 2, 7, 9).

Real device nodes, FIFOs, symlinks, tmpfs mounts and pipes, through real ``archtools``
subprocesses (``python -m archtools``, so the CLI's own error mapping runs).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from archtools.analysis.synth import synth_run
from archtools.errors import ArchtoolsError, ArchtoolsFailure
from archtools.io import (
    MAX_INT_DIGITS,
    MAX_JSON_DEPTH,
    atomic_write_text,
    check_regular_file,
    read_text_file,
)
from archtools.space import Arch
from archtools.spec import ArchSpec, dumps_spec, load_spec, save_spec

CID = Arch((1,) * 16, 2).compact_id()
TIMEOUT = 60  # seconds: a read that blocks would end here, failing the test


def cli(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "archtools", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        env={**{k: v for k, v in os.environ.items() if k != "ARCHTOOLS_DEBUG"}, **(env or {})},
    )


@pytest.fixture
def cli_here(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> Any:
    """The CLI's ``main()`` in this process (its error mapping, no interpreter start-up)."""
    from archtools.cli.main import main

    monkeypatch.delenv("ARCHTOOLS_DEBUG", raising=False)

    def run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        for k, v in (env or {}).items():
            monkeypatch.setenv(k, v)
        capsys.readouterr()
        try:
            main(list(args))
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(list(args), code, out, err)

    return run


def one_error_line(res: subprocess.CompletedProcess[str], code: int, *parts: str) -> str:
    """The single ``archtools: error:`` line of a run that exited ``code`` (no traceback)."""
    assert res.returncode == code, (res.returncode, res.stdout, res.stderr)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("archtools: error: "), res.stderr
    for p in parts:
        assert p in lines[0], (p, lines[0])
    assert "Error:" not in lines[0] and "Errno" not in lines[0]  # no Python class names
    return lines[0]


@pytest.fixture
def devfull(tmp_path: Path) -> Path:
    """A real character device node with /dev/full's numbers (1, 7)."""
    p = tmp_path / "devfull"
    try:
        os.mknod(p, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
    except PermissionError:
        pytest.skip("mknod needs root")
    return p


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    p = tmp_path / "fifo"
    os.mkfifo(p)
    return p


@pytest.fixture
def good_spec(tmp_path: Path) -> Path:
    p = tmp_path / "ok.json"
    save_spec(ArchSpec.from_arch(Arch((1,) * 16, 0), height=64, width=64, keypoints=9), p)
    return p


@contextlib.contextmanager
def tmpfs(d: Path, options: str) -> Iterator[Path]:
    """A real tmpfs mounted at ``d`` (root only; skipped where mount is not allowed)."""
    d.mkdir()
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(d)], capture_output=True, text=True
    )
    if res.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=True)


# finding 1: output targets


def test_device_node_target_is_refused_and_left_alone(
    devfull: Path, tmp_path: Path, cli_here: Any
) -> None:
    run = synth_run(tmp_path / "run", steps=20, height=64, width=64)
    for args in (
        ["spec", "from-id", CID, "-o", str(devfull)],
        ["discretize", str(run), "-o", str(devfull)],
    ):
        one_error_line(cli_here(*args), 2, str(devfull), "character device", "refusing")
        assert stat.S_ISCHR(os.lstat(devfull).st_mode)
        assert os.major(os.lstat(devfull).st_rdev) == 1
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []


def test_fifo_and_directory_targets_are_refused(fifo: Path, tmp_path: Path, cli_here: Any) -> None:
    one_error_line(cli_here("spec", "schema", "-o", str(fifo)), 2, str(fifo), "FIFO")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    one_error_line(cli_here("spec", "from-id", CID, "-o", str(tmp_path)), 2, "a directory")


def test_symlink_target_is_followed_never_replaced(tmp_path: Path, cli_here: Any) -> None:
    real = tmp_path / "real.json"
    real.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(real)
    res = cli_here("spec", "from-id", CID, "-o", str(link))
    assert res.returncode == 0, res.stderr
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert load_spec(real).compact_id() == CID
    # a link to a new file in an existing directory creates that file, the link stays
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "new.json")
    assert cli_here("spec", "from-id", CID, "-o", str(dangling)).returncode == 0
    assert dangling.is_symlink() and load_spec(tmp_path / "new.json").compact_id() == CID
    # a link to a device is refused like the device
    to_dir = tmp_path / "to_dir"
    to_dir.symlink_to(tmp_path)
    one_error_line(cli_here("spec", "from-id", CID, "-o", str(to_dir)), 2, "a directory")
    assert to_dir.is_symlink()


def test_dash_writes_to_stdout(tmp_path: Path, cli_here: Any) -> None:
    res = cli_here("spec", "from-id", CID, "-o", "-")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["fusion"] == "se"
    assert not (Path.cwd() / "-").exists()
    assert res.stderr == ""  # no "wrote -"


def test_every_writer_shares_the_target_check(fifo: Path, tmp_path: Path) -> None:
    from archtools.analysis.graph import arch_graph, write_graph
    from archtools.analysis.plots import save_figure
    from archtools.analysis.report import write_report

    spec = ArchSpec.from_arch(Arch((1,) * 16, 0), height=64, width=64, keypoints=9)
    import matplotlib.figure

    writers = {
        "atomic_write_text": lambda p: atomic_write_text(p, "x"),
        "save_spec": lambda p: save_spec(spec, p),
        "save_figure": lambda p: save_figure(matplotlib.figure.Figure(), p),
        "write_graph": lambda p: write_graph(arch_graph(spec), p),
    }
    for name, write in writers.items():
        target = tmp_path / (name + (".png" if name == "save_figure" else ".json"))
        os.mkfifo(target)
        with pytest.raises(ArchtoolsError, match="FIFO") as info:
            write(target)
        assert str(target) in str(info.value), name
    # a report's output directory that is a file
    f = tmp_path / "existing_file"
    f.write_text("keep\n")
    save_spec(spec, tmp_path / "s.json")
    with pytest.raises(ArchtoolsError, match="not a directory"):
        write_report([tmp_path / "s.json"], f)
    assert f.read_text() == "keep\n"


# finding 2: bounded reads


def test_validate_dev_zero_and_fifo_return_at_once(fifo: Path) -> None:
    for p in (Path("/dev/zero"), fifo):
        res = cli("validate", str(p))
        assert res.returncode == 2
        assert res.stderr.startswith(f"invalid: {p}: cannot read spec: not a regular file")


def test_fifo_config_and_trace_are_refused_at_once(fifo: Path, tmp_path: Path) -> None:
    # each in a subprocess with a timeout: a blocking open would hang the test process
    run = synth_run(tmp_path / "run", steps=10, height=64, width=64, config=False)
    os.mkfifo(run / "config.json")
    fifo_run = tmp_path / "fifo_run"
    fifo_run.mkdir()
    os.mkfifo(fifo_run / "gates.csv")
    code = (
        "import sys\n"
        "from archtools.errors import ArchtoolsError\n"
        "from archtools.search.config import load_config_file\n"
        "from archtools.analysis.trace import read_trace\n"
        "from archtools.analysis.tracefile import read_gates\n"
        f"for f in (lambda: load_config_file({str(fifo)!r}), lambda: read_gates({str(fifo)!r}),"
        f" lambda: read_trace({str(run)!r}), lambda: read_trace({str(fifo_run)!r}),"
        f" lambda: read_trace({str(fifo_run / 'gates.csv')!r})):\n"
        "    try:\n"
        "        f()\n"
        "    except ArchtoolsError as e:\n"
        "        print(e)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=TIMEOUT
    )
    lines = res.stdout.splitlines()
    assert len(lines) == 5, res.stderr
    assert all("FIFO" in x for x in lines), lines
    assert lines[0].startswith(str(fifo)) and lines[2].startswith(str(run / "config.json"))
    assert lines[3].startswith(str(fifo_run / "gates.csv")) and lines[4] == lines[3]


def test_size_cap_is_configurable(good_spec: Path, cli_here: Any) -> None:
    size = good_spec.stat().st_size
    assert cli_here("validate", str(good_spec)).returncode == 0
    res = cli_here("validate", str(good_spec), env={"ARCHTOOLS_MAX_SPEC_BYTES": str(size - 1)})
    assert res.returncode == 2
    assert f"{good_spec}: cannot read spec: larger than {size - 1:,} bytes" in res.stderr
    assert "ARCHTOOLS_MAX_SPEC_BYTES" in res.stderr
    with pytest.raises(ArchtoolsError, match="larger than 10 bytes"):
        read_text_file(good_spec, "spec", limit=10)


def test_deep_nesting_and_huge_integers_name_the_file(
    good_spec: Path, tmp_path: Path, cli_here: Any
) -> None:
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    digits = tmp_path / "digits.json"
    d = json.loads(good_spec.read_text())
    d["keypoints"] = 10**4999  # 5000 digits
    old = sys.get_int_max_str_digits()
    sys.set_int_max_str_digits(0)
    try:
        digits.write_text(json.dumps(d))
    finally:
        sys.set_int_max_str_digits(old)
    meta_deep = tmp_path / "meta_deep.json"
    d = json.loads(good_spec.read_text())
    d["meta"] = json.loads("[" * (MAX_JSON_DEPTH + 5) + "]" * (MAX_JSON_DEPTH + 5))
    meta_deep.write_text(json.dumps(d))
    res = cli_here(
        "validate", str(good_spec), str(deep), str(digits), str(meta_deep), str(good_spec)
    )
    assert res.returncode == 2
    # every file has its own line, the good ones too
    assert res.stdout.splitlines() == [f"ok {good_spec} ({load_spec(good_spec).compact_id()})"] * 2
    err = res.stderr.splitlines()
    assert len(err) == 3, res.stderr
    assert err[0].startswith(f"invalid: {deep}: ") and "nesting deeper than" in err[0]
    assert err[1].startswith(f"invalid: {digits}: ") and "5000 digits" in err[1]
    assert str(MAX_INT_DIGITS) in err[1]
    assert err[2].startswith(f"invalid: {meta_deep}: $.meta[0]") and "nesting" in err[2]


def test_not_utf8_says_offset_and_value(tmp_path: Path) -> None:
    p = tmp_path / "latin.json"
    p.write_bytes(b'{"name": "caf\xe9"}')
    with pytest.raises(ArchtoolsError, match=r"not UTF-8 \(byte 0xe9 at offset 13\)"):
        load_spec(p)


def test_regular_file_check_names_the_kind(devfull: Path) -> None:
    with pytest.raises(ArchtoolsError, match="character device"):
        check_regular_file(devfull, "trace")


# finding 7: clean errors, warnings and pipes


def test_report_onto_an_existing_file(tmp_path: Path, good_spec: Path, cli_here: Any) -> None:
    f = tmp_path / "existing_file"
    f.write_text("keep\n")
    one_error_line(cli_here("report", str(good_spec), "-o", str(f)), 2, str(f), "not a directory")
    assert f.read_text() == "keep\n"


def test_no_space_left_names_the_target(tmp_path: Path, cli_here: Any) -> None:
    with tmpfs(tmp_path / "small", "size=64k") as d:
        filler = d / "filler"
        with contextlib.suppress(OSError), filler.open("wb") as fh:
            fh.write(b"\0" * (1 << 20))  # fills the 64 KiB file system
        target = d / "spec.json"
        line = one_error_line(cli_here("spec", "from-id", CID, "-o", str(target)), 1, str(target))
        assert "No space left on device" in line and ".tmp" not in line
        assert sorted(p.name for p in d.iterdir()) == ["filler"]  # no temporary file left
        # in the library: an ArchtoolsFailure naming the target
        with pytest.raises(ArchtoolsFailure, match=f"^{target}: cannot write: No space"):
            atomic_write_text(target, dumps_spec(load_spec(good_spec_path(tmp_path))))


def good_spec_path(d: Path) -> Path:
    p = d / "good.json"
    save_spec(ArchSpec.from_arch(Arch((1,) * 16, 0), height=64, width=64, keypoints=9), p)
    return p


def test_read_only_target_names_the_target(tmp_path: Path, cli_here: Any) -> None:
    with tmpfs(tmp_path / "ro", "ro,size=64k") as d:
        target = d / "spec.json"
        line = one_error_line(cli_here("spec", "from-id", CID, "-o", str(target)), 2, str(target))
        assert "Read-only file system" in line and ".tmp" not in line


def test_broken_pipe_ends_quietly() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "archtools", "sample", "--n", "2000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    assert json.loads(proc.stdout.readline())["format"] == "archtools.arch/1"
    proc.stdout.close()  # what `| head -1` does
    code = proc.wait(timeout=TIMEOUT)
    err = proc.stderr.read().decode()
    assert code in (0, 141), (code, err)
    assert err == ""


def _damaged_run(tmp_path: Path) -> Path:
    run = synth_run(tmp_path / "run", steps=12, height=64, width=64)
    p = run / "gates.csv"
    lines = p.read_bytes().splitlines(keepends=True)
    lines[700] = b"garbage line\n"
    p.write_bytes(b"".join(lines))
    return run


def test_warnings_are_one_clean_line(tmp_path: Path) -> None:
    run = _damaged_run(tmp_path)
    for args in (["trace", str(run)], ["plot", "gates", str(run), "-o", str(tmp_path / "g.png")]):
        res = cli(*args)
        assert res.returncode == 0, res.stderr
        warn = [x for x in res.stderr.splitlines() if "gates.csv" in x]
        assert len(warn) == 1, res.stderr  # once, not again from Python's warning machinery
        assert warn[0].startswith("warning: ") and "1 row(s) skipped" in warn[0]
        assert "warnings.warn" not in res.stderr and "TraceDamage" not in res.stderr
        assert ".py:" not in res.stderr  # no source file and line


# finding 9: compact ids


@pytest.mark.parametrize("fusion", ["03", "+3", " 3", "\u0663", "\uff13", "3.0"])
def test_compact_id_fusion_is_canonical_ascii(fusion: str, cli_here: Any) -> None:
    masks = CID.split(":")[2]
    one_error_line(cli_here("spec", "from-id", f"fpgnas-v1:{fusion}:{masks}"), 2, "bad fusion")

"""The README as a newcomer follows it: its tour and its API block, run from a fresh checkout.

A fresh clone has no ``runs/``: the tour runs in an empty directory holding only what the
repository ships that the tour names (the committed demo spec), every ``archtools`` command of
its ``console``/``bash`` blocks in order through the real entry point. The API block is
extracted and executed.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from archtools.cli.main import main
from archtools.flops import arch_cost
from archtools.flops.format import cost_table
from archtools.space import SearchSpace
from archtools.spec import ArchSpec

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_arch_cost_takes_a_spec_as_well_as_an_arch() -> None:
    arch = SearchSpace.full().sample(1, rng=5)[0]
    spec = ArchSpec.from_arch(arch, name="s", height=128, width=96, keypoints=11)
    want = arch_cost(arch, 128, 96, 11)
    assert arch_cost(spec).total_flops == want.total_flops  # its own input and K
    assert arch_cost(spec, 512, 512).total_flops == arch_cost(arch, 512, 512, 11).total_flops
    assert cost_table(spec).data == cost_table(arch, 128, 96, 11).data


def _section(title: str) -> str:
    """The README's section whose ``## `` heading starts with ``title``, to the next one."""
    text = README.read_text(encoding="utf-8")
    m = re.search(rf"^## {re.escape(title)}.*?$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert m is not None, f"README has no section '## {title}...'"
    return m.group(1)


def _blocks(section: str, *langs: str) -> list[tuple[str, str]]:
    return [(lang, body) for lang, body in re.findall(r"^```(\w+)\n(.*?)^```", section, re.M | re.S)
            if lang in langs]  # fmt: skip


def _fresh_checkout(tmp: Path, shipped: list[str]) -> Path:
    """A directory holding only the repository's files the README names (no ``runs/``), as a
    fresh clone has them: in a git checkout the committed version (``make demo`` rewrites
    ``reports/demo-search/`` in the working tree, with another architecture on another CPU),
    elsewhere (an unpacked archive) the file as it is."""
    for rel in shipped:
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / ".git").exists():  # a file a fresh clone has: tracked by git, as committed
            shown = subprocess.run(["git", "show", f"HEAD:{rel}"], cwd=ROOT, check=True,
                                   capture_output=True)  # fmt: skip
            (tmp / rel).write_bytes(shown.stdout)
        else:
            shutil.copy(ROOT / rel, tmp / rel)
    assert not (tmp / "runs").exists()
    return tmp


def _run(line: str, capsys: pytest.CaptureFixture[str]) -> str:
    """One ``archtools ...`` line of the tour through the CLI entry point (``> FILE`` honoured)."""
    line = line.split("  #")[0].strip()
    target = None
    if " > " in line:
        line, target = (part.strip() for part in line.split(" > "))
    args = shlex.split(line)
    assert args[0] == "archtools", line
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        main(args[1:])
    out = capsys.readouterr()
    assert info.value.code in (0, None), f"{line}: {out.err}"
    if target is not None:
        Path(target).write_text(out.out, encoding="utf-8")
    return out.out


@pytest.mark.slow
def test_the_tour_runs_top_to_bottom_on_a_fresh_checkout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    tour = _section("A tour")
    shipped = sorted(set(re.findall(r"reports/[\w./-]+\.json", tour)))
    assert shipped == ["reports/demo-search/final_spec.json"]
    monkeypatch.chdir(_fresh_checkout(tmp_path, shipped))
    ran = 0
    for lang, body in _blocks(tour, "console", "bash"):
        lines = body.splitlines()
        if lang == "console":  # "$ command" then its output, shown as the command prints it
            cmds = [i for i, line in enumerate(lines) if line.startswith("$ ")]
            for k, i in enumerate(cmds):
                shown = lines[i + 1 : cmds[k + 1] if k + 1 < len(cmds) else len(lines)]
                out = _run(lines[i][2:], capsys)
                if shown and shown[-1] != "...":
                    assert [s.rstrip() for s in out.splitlines()] == shown, lines[i]
                ran += 1
        else:
            for line in lines:
                if line.strip() and not line.startswith("#"):
                    _run(line, capsys)
                    ran += 1
    assert ran >= 8
    assert (tmp_path / "runs" / "tiny" / "final_spec.json").is_file()


def test_the_api_section_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    api = _section("Python API")
    code = "\n".join(body for _, body in _blocks(api, "python"))
    for name in ("load_spec", "arch_cost", "build_network", "convention=", "sample_specs_under"):
        assert name in code, name
    shipped = sorted(set(re.findall(r"reports/[\w./-]+\.json", code)))
    monkeypatch.chdir(_fresh_checkout(tmp_path, shipped))
    exec(compile(code, "README.md (Python API)", "exec"), {"__name__": "readme"})


def test_the_tour_comes_first_and_names_every_convention_command() -> None:
    text = README.read_text(encoding="utf-8")
    heads = re.findall(r"^## (.*)$", text, re.M)
    assert heads[1].startswith("A tour") and heads[2] == "Python API", heads[:3]
    assert text[: text.index("## A tour")].count("\n") < 40  # the tour is near the top
    # the commands said to take --convention are those that do
    import typer

    from archtools.cli.main import app

    def walk(c: object, p: tuple[str, ...] = ()) -> list[tuple[str, object]]:
        subs = getattr(c, "commands", None) or {}
        return [(" ".join(p), c), *(x for n, s in subs.items() for x in walk(s, (*p, n)))]

    have = {name for name, c in walk(typer.main.get_command(app))
            if any("--convention" in q.opts for q in c.params)}  # type: ignore[attr-defined]  # fmt: skip
    m = re.search(r"`--convention NAME` \(on (.*?)(?:, no short form|\))", text, re.S)
    assert m is not None
    said = set(re.findall(r"`([a-z][a-z ]*)`", m.group(1)))
    assert said == have, (said, have)

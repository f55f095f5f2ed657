"""What every test shares: an isolated cache directory, torch's thread count, expensive fixtures.

``make test`` runs the suite in two processes (pytest-xdist, ``-n 2 --dist loadgroup``):

* ``ARCHTOOLS_CACHE_DIR`` points at a fresh directory for the whole run (the controller makes
  it before the workers start, so they and every subprocess a test starts share it): the tests
  never read or write the user's real cache (``~/.cache/archtools``), and the native kernels
  are compiled once per run (``kernels/build.py`` compiles under a file lock). A directory
  given in the environment is kept (``.ci/run`` shares one across its pytest runs).
* A test that changes torch's thread count (an in-process search sets ``num_threads``) gets it
  put back, so no later test in the same worker runs with fewer threads than it expects.
* Tests that share a module-scoped fixture (a search, a study, a data set) form one
  ``xdist_group``: one worker runs them, so the fixture is computed once per run.
* What many tests in several files read (the networks the FLOPs proofs count) is built once
  per process, as session-scoped fixtures here; those are not grouped (each of the two
  workers builds its own copy, so the proofs still spread over both).
* The longest work goes first: xdist hands out work units (a group, or a test) in collection
  order, so the tests are reordered by the units' expected seconds, longest first (the rule
  that keeps two workers finishing together: a long test started last would run on alone).
  The seconds are a past run's (``tests/durations.json``; ``make test-durations`` rewrites it,
  through this file's ``--write-durations PATH``);
  a test it does not list counts as a tenth of a second. Within a unit, and among equal
  units, the collection order stays.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

_MADE_CACHE: list[str] = []
_SECONDS: dict[str, float] = {}


def pytest_addoption(parser: pytest.Parser) -> None:
    """``--write-durations PATH``: the run's seconds per test, for the work order."""
    parser.addoption("--write-durations", metavar="PATH", default=None,
                     help="write each test's seconds (setup + call + teardown, 1 s and more) "
                     "as JSON to PATH (tests/durations.json orders the work)")  # fmt: skip


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Each test's seconds, added up over its phases (under xdist: in the controller)."""
    _SECONDS[report.nodeid] = _SECONDS.get(report.nodeid, 0.0) + report.duration


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Write ``--write-durations`` (the controller or a run without workers; atomically)."""
    path = session.config.getoption("--write-durations")
    if not path or hasattr(session.config, "workerinput"):
        return
    data = {k: round(v, 1) for k, v in sorted(_SECONDS.items()) if v >= 1.0}
    tmp = f"{path}.tmp"
    Path(tmp).write_text(json.dumps(data, indent=0, sort_keys=True) + "\n")
    os.replace(tmp, path)


def pytest_configure(config: pytest.Config) -> None:
    """One cache directory for the run, unless the environment names one."""
    if not os.environ.get("ARCHTOOLS_CACHE_DIR"):
        path = tempfile.mkdtemp(prefix="archtools-test-cache-")
        os.environ["ARCHTOOLS_CACHE_DIR"] = path
        _MADE_CACHE.append(path)


def pytest_unconfigure(config: pytest.Config) -> None:
    """The run's own cache directory goes (one given in the environment stays)."""
    for path in _MADE_CACHE:
        shutil.rmtree(path, ignore_errors=True)
    _MADE_CACHE.clear()


def _shared_fixtures(item: pytest.Item) -> list[str]:
    """The project's module-scoped fixtures ``item`` uses (plugins' and session ones left out)."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:  # a doctest
        return []
    keys = []
    for name, defs in info.name2fixturedefs.items():
        for d in defs:
            if d.scope in ("module", "package") and d.baseid:
                keys.append(f"{d.baseid}::{name}")
    return keys


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests that share a module-scoped fixture of the project form one
    ``xdist_group`` (transitively: two fixtures used by one test join their groups), so that
    under ``--dist loadgroup`` one worker computes each fixture once. A test marked with an
    ``xdist_group`` of its own keeps it."""
    parent: dict[str, str] = {}

    def root(k: str) -> str:
        while parent.setdefault(k, k) != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    uses = []
    for item in items:
        keys = [] if item.get_closest_marker("xdist_group") else _shared_fixtures(item)
        for k in keys[1:]:
            parent[root(k)] = root(keys[0])
        uses.append(keys)
    for item, keys in zip(items, uses, strict=True):
        if keys:
            item.add_marker(pytest.mark.xdist_group(root(keys[0])))
    items[:] = longest_first(items, _expected_seconds())


DURATIONS = Path(__file__).with_name("durations.json")
"""Seconds per test id (setup + call + teardown) of a past run: the work order's estimate."""
UNLISTED_S = 0.1


def _expected_seconds() -> dict[str, float]:
    try:
        data = json.loads(DURATIONS.read_text())
    except (OSError, ValueError):
        return {}
    return {str(k): float(v) for k, v in data.items()} if isinstance(data, dict) else {}


def _unit(item: pytest.Item) -> str:
    """The work unit xdist's ``loadgroup`` hands out whole: the test's group, else the test."""
    mark = item.get_closest_marker("xdist_group")
    if mark is not None:
        return "group:" + str(mark.args[0] if mark.args else mark.kwargs.get("name", ""))
    return item.nodeid


def longest_first(items: list[pytest.Item], seconds: dict[str, float]) -> list[pytest.Item]:
    """``items`` with their work units in decreasing expected seconds (stable)."""
    order: dict[str, int] = {}
    cost: dict[str, float] = {}
    for i, item in enumerate(items):
        u = _unit(item)
        order.setdefault(u, i)
        cost[u] = cost.get(u, 0.0) + seconds.get(item.nodeid, UNLISTED_S)
    return sorted(items, key=lambda it: (-cost[_unit(it)], order[_unit(it)]))


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    """torch's intra-op thread count as it was before the test."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)


@pytest.fixture(scope="session")
def all_candidates_network() -> Any:
    """The network holding every candidate on every layer and every fusion, default keypoints
    (what the dialect proofs and ``verify_space`` count; counting leaves it as built)."""
    from archtools.flops.tables import DEFAULT_KEYPOINTS
    from archtools.nn import build_all_candidates_network

    return build_all_candidates_network(DEFAULT_KEYPOINTS)


@pytest.fixture(scope="session")
def proof_networks() -> list[tuple[Any, Any]]:
    """``(arch, network)`` for each of :func:`archtools.verify.whole_network_archs` (one per
    fusion)."""
    from archtools.flops.tables import DEFAULT_KEYPOINTS
    from archtools.nn import build_network
    from archtools.verify import whole_network_archs

    return [(a, build_network(a, keypoints=DEFAULT_KEYPOINTS)) for a in whole_network_archs()]

"""A small search on the synthetic data that finishes in a few minutes on two CPU cores.

:func:`run_demo_search` is what the README's main command runs. It searches a restricted space
(four candidates of very different cost on every layer, all four fusions) at 64 x 64 with a
budget of 40 % of that supernet, for :data:`DEMO_STEPS` steps. At this size the paper's hinge
in absolute GFLOPs would be about 64 times weaker than at 512 x 512, so the demo measures the
excess in units of the budget (``flops_unit: budget``, the default) with lambda 10 -> 100 and
the default architecture learning rate (0.05 -> 0.002), so that the expected FLOPs reach the
budget within the run. Everything else is the paper's default.

Example:
    >>> from archtools.search.config import build_search_config
    >>> cfg = build_search_config(DEMO_SETTINGS).resolved()
    >>> cfg.height, len(cfg.space().fusions), round(cfg.budget_gflops, 4)
    (64, 4, 0.0301)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from archtools.search.config import build_search_config
from archtools.search.rundir import clear_run
from archtools.space.macro import DEFAULT_PRESET, PRESETS

if TYPE_CHECKING:  # the trainer (and torch) load when a search runs, not for the tour's tables
    from archtools.search.trainer import SearchResult

__all__ = [
    "DEMO_CANDIDATES",
    "DEMO_PRESETS",
    "DEMO_SETTINGS",
    "DEMO_STEPS",
    "clear_run",
    "run_demo",
    "run_demo_search",
]

DEMO_CANDIDATES = ("k3_e1_g3", "k3_e3_g5", "k5_e6_g3", "skip")
"""Cheap, middle and dear blocks, and skip: a space where the budget forces real choices."""
DEMO_STEPS = 120
DEMO_SETTINGS: dict[str, Any] = {
    "height": 64,
    "width": 64,
    "batch_size": 2,
    "train_size": 48,
    "val_size": 24,
    "candidates": list(DEMO_CANDIDATES),
    "budget_fraction": 0.4,
    "flops_unit": "budget",
    "lambda_start": 10.0,
    "lambda_end": 100.0,
    "eps_end": 0.01,
    "checkpoint_every": 20,
    "num_threads": 1,
}
"""The demo's config beyond the defaults (see the module docstring for why)."""


def run_demo_search(
    out_dir: str | Path,
    steps: int = DEMO_STEPS,
    *,
    gate: str = "polarized",
    seed: int = 0,
    progress: bool = True,
    overwrite: bool = True,
    **overrides: Any,
) -> SearchResult:
    """Run the demo search into ``out_dir``.

    Args:
        out_dir: the run directory to write; a previous run there is replaced when
            ``overwrite`` (``restart``: only the files a run writes are removed, under the
            run's lock).
        steps: search steps (each a weights step and an architecture step).
        gate: ``polarized``, ``softmax`` or ``sigmoid``.
        seed: the run's seed.
        progress: show a progress bar.
        overwrite: replace a previous run in ``out_dir`` (else refuse to start over it).
        **overrides: any other config key (see :class:`~archtools.search.config.SearchConfig`).

    Returns:
        The search result (``result.summary`` is ``run.json``).
    """
    from archtools.search.trainer import run_search

    cfg = build_search_config(
        DEMO_SETTINGS,
        {"steps": steps, "gate": gate, "seed": seed, "progress": progress, **overrides},
        source="demo",
    )
    return run_search(cfg, out_dir, restart=overwrite)


DEMO_PRESETS = tuple(PRESETS)
"""The presets the tour tabulates and verifies: all of them."""


def run_demo(
    reports: str | Path = "reports",
    runs: str | Path = "runs",
    *,
    verify: bool = True,
    search: bool = True,
    say: Callable[[str], None] = print,
) -> None:
    """The README's main job (``archtools demo``): a tour of the space, then the demo search.

    In order: the space's exact size; the tables verified against fvcore at both presets
    (one trace per preset of a network holding every candidate), when ``verify``; the space
    report ``reports/fpgnas-v1.md`` with the per-layer FLOPs tables as CSV in
    ``reports/tables``; then, when ``search``, :func:`run_demo_search` into ``runs/demo`` and
    its report and a copy of its ``final_spec.json`` into ``reports/demo-search`` (the spec
    the README's tour starts from, shipped with the repository). Each step says what it did
    through ``say``.

    Raises:
        ArchtoolsFailure: the analytic tables disagree with fvcore (nothing is written).
    """
    import time

    from archtools.budget import budget_report_section
    from archtools.errors import ArchtoolsFailure
    from archtools.flops.report import space_report_markdown, write_space_tables
    from archtools.io import atomic_write_text
    from archtools.space import SearchSpace, get_preset

    reports, runs = Path(reports), Path(runs)
    sp = SearchSpace.full()
    say(f"fpgnas-v1 search space: {sp.size()} architectures (log10 = {sp.log10_size():.4f})")
    verified: dict[str, str] = {}
    if verify:
        from archtools.verify import verify_space

        for name in DEMO_PRESETS:
            p = get_preset(name)
            t = time.perf_counter()
            rep = verify_space(p.height, p.width, p.keypoints)
            say(f"verify {name}: {rep.summary()} [{time.perf_counter() - t:.1f} s]")
            verified[name] = rep.summary()
            if not rep.ok:
                raise ArchtoolsFailure(
                    f"analytic table disagrees with fvcore at {name}: {rep.mismatches[0]}"
                )
    p = get_preset(DEFAULT_PRESET)
    extra = [budget_report_section(p.height, p.width)]
    report = reports / "fpgnas-v1.md"
    atomic_write_text(report, space_report_markdown(DEMO_PRESETS, verified, extra))
    tables = write_space_tables(reports / "tables", DEMO_PRESETS)
    say(f"wrote {report} and {len(tables)} CSV tables in {reports / 'tables'}")
    if not search:
        return
    from archtools.analysis.report import write_report

    run_dir = runs / "demo"
    t = time.perf_counter()
    run_demo_search(run_dir)
    say(f"demo search written to {run_dir} [{time.perf_counter() - t:.1f} s]")
    out = reports / "demo-search"
    write_report([run_dir], out)
    # the spec the README's tour starts from ships with the repository: the demo's own
    final = (run_dir / "final_spec.json").read_text(encoding="utf-8")
    atomic_write_text(out / "final_spec.json", final)
    say(f"report of the demo search and its final_spec.json written to {out}")

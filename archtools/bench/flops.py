"""Benchmark: the analytic FLOPs table against fvcore, the CLI against ``import torch``; the
dialects page.

In one run it measures (1) the full analytic table (16 x 19 candidates + 4 fusions + stem and
head) at resolutions never computed before in the process (so no cache helps), against one
fvcore trace of a network holding the same candidates; (2) ``archtools flops spec.json`` and
``archtools flops spec.json --compare`` end to end in a fresh interpreter against
``python -c "import torch"``. Figures go to ``reports/bench-flops.md``.
:func:`write_dialects_report` writes ``reports/flops-dialects.md`` (every dialect on the demo
architecture and on samples at the paper's budgets).
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from archtools.io import atomic_write_text


def machine_line() -> str:
    """A one-line description of this machine for benchmark reports (CPU model, vector
    features, caches, Python)."""
    from archtools.bench.supernet import cpu_info, cpu_line

    return f"{cpu_line(cpu_info())}; Python {platform.python_version()}"


def _time_analytic(sizes: list[tuple[int, int]]) -> list[float]:
    from archtools.flops.tables import _space_costs

    out = []
    for h, w in sizes:
        t = time.perf_counter()
        _space_costs(h, w, 9, "fvcore")
        out.append(time.perf_counter() - t)
    return out


def _time_fvcore(height: int, width: int) -> float:
    from archtools.nn import build_all_candidates_network
    from archtools.verify import fvcore_by_module

    model = build_all_candidates_network(9)
    t = time.perf_counter()
    fvcore_by_module(model, height, width)
    return time.perf_counter() - t


def _time_cmd(cmd: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run_flops_bench(height: int = 320, width: int = 416, repeats: int = 5) -> dict[str, Any]:
    """Run the benchmark; returns the figures (seconds and ratios)."""
    from archtools.space import SearchSpace
    from archtools.spec import ArchSpec, save_spec

    sizes = [(height + i, width + 2 * i) for i in range(repeats)]
    analytic = statistics.median(_time_analytic(sizes))
    fvcore = _time_fvcore(height, width)
    with tempfile.TemporaryDirectory() as d:
        spec_path = Path(d) / "spec.json"
        arch = SearchSpace.full().sample(1, rng=0)[0]
        save_spec(
            ArchSpec.from_arch(arch, name="bench", height=512, width=512, keypoints=9), spec_path
        )
        cli = _time_cmd([sys.executable, "-m", "archtools", "flops", str(spec_path)], repeats)
        compare = _time_cmd(
            [sys.executable, "-m", "archtools", "flops", str(spec_path), "--compare"], repeats
        )
        torch_import = _time_cmd([sys.executable, "-c", "import torch"], repeats)
    return {
        "resolution": f"{height}x{width}",
        "analytic_table_s": analytic,
        "fvcore_trace_s": fvcore,
        "table_speedup": fvcore / analytic,
        "cli_flops_s": cli,
        "import_torch_s": torch_import,
        "cli_over_torch_import": cli / torch_import,
        "cli_compare_s": compare,
        "compare_over_torch_import": compare / torch_import,
        "goals": {
            "table_speedup >= 1000": fvcore / analytic >= 1000,
            "cli < 0.5 x import torch": cli < 0.5 * torch_import,
            "compare < 0.5 x import torch": compare < 0.5 * torch_import,
        },
        "machine": machine_line(),
        "load_average": os.getloadavg()[0],
    }


def write_flops_report(res: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write the figures as Markdown (atomically)."""
    g = res["goals"]
    met = {True: "met", False: "NOT met"}
    rows = [
        [
            "full analytic table (16 x 19 candidates, 4 fusions, stem, head) at "
            f"{res['resolution']}, uncached",
            f"{res['analytic_table_s'] * 1e3:.2f} ms",
            f"one fvcore trace of the same: {res['fvcore_trace_s']:.2f} s",
            f"{res['table_speedup']:,.0f}x faster",
            f">= 1000x: {met[g['table_speedup >= 1000']]}",
        ],
        [
            "`archtools flops spec.json` end to end (fresh interpreter)",
            f"{res['cli_flops_s']:.3f} s",
            f'`python -c "import torch"`: {res["import_torch_s"]:.3f} s',
            f"{res['cli_over_torch_import']:.2f} of it",
            f"< 0.5: {met[g['cli < 0.5 x import torch']]}",
        ],
        [
            "`archtools flops spec.json --compare` (every dialect) end to end",
            f"{res['cli_compare_s']:.3f} s",
            f'`python -c "import torch"`: {res["import_torch_s"]:.3f} s',
            f"{res['compare_over_torch_import']:.2f} of it",
            f"< 0.5: {met[g['compare < 0.5 x import torch']]}",
        ],
    ]
    lines = [
        "# Benchmark: analytic FLOPs against fvcore",
        "",
        f"Generated by `archtools bench flops` on {res['machine']}; 1-minute load average "
        f"at the end of the run: {res.get('load_average', float('nan')):.1f} (other work shares "
        "the CPUs when it exceeds their count: ratios, both sides timed alike, hold better "
        "than absolute times).",
        "",
        "| what | time | baseline | ratio | goal |",
        "|---|---|---|---|---|",
        *("| " + " | ".join(r) + " |" for r in rows),
        "",
        "Times are medians of several runs (the fvcore trace runs once).",
        "Both sides compute the same integers (`tests/test_verify.py` checks every figure).",
        "",
    ]
    atomic_write_text(path, "\n".join(lines))


DEMO_ARCH_ID = (
    "fpgnas-v1:2:40401.40009.40409.40401.40409.40409.40408.40008.40409.00401.40409.40009"
    ".00008.40000.40001.40000"
)
"""The committed demo architecture (the README's ``archtools flops`` example)."""

PAPER_BUDGETS_GFLOPS = (5, 10)
"""The paper's two budgets (GFLOPs at 512 x 512)."""


def _dialect_rows(arch: Any, h: int, w: int) -> list[str]:
    from archtools.flops.compare import KIND_ORDER, compare_dialects

    c = compare_dialects(arch, h, w)
    kinds = [k.value for k in KIND_ORDER[:5]]
    lines = [
        "| dialect | GFLOPs | x fvcore | " + " | ".join(f"{k} (M)" for k in kinds) + " |",
        "|---|---|---|" + "---|" * len(kinds),
    ]
    for d in c.data["dialects"]:
        cells = [f"{d['by_op'][k] / 1e6:,.2f}" for k in kinds]
        lines.append(
            f"| `{d['name']}` | {d['total_gflops']:.4f} | {d['ratio']:.4f} | "
            + " | ".join(cells)
            + " |"
        )
    return lines


def _share_rows(arch: Any, h: int, w: int) -> list[str]:
    from archtools.flops.compare import op_quantities
    from archtools.flops.tables import arch_cost

    cost = arch_cost(arch, h, w)
    q = op_quantities(cost.ops)
    total = cost.total_flops
    ew = sum(o.elems for o in cost.ops if o.kind.value == "elementwise")
    rows = [
        ("conv multiply-adds M (counted by all)", q["M"]),
        ("  of which grouped (depthwise) convs", q["M_grouped"]),
        ("batch-norm input elements E (fvcore counts 2E)", q["E"]),
        ("SiLU elements (ptflops, deepspeed, calflops count S)", q["S_silu"]),
        ("sigmoid elements (counted by none)", q["S_sigmoid"]),
        ("element-wise mul/add outputs (counted by none)", ew),
        ("global pooling input elements Pin", q["Pin"]),
        ("bilinear upsampling outputs Uout (fvcore counts 4 Uout)", q["Uout"]),
        ("conv bias outputs B", q["B"]),
    ]
    return ["| quantity | count | share of fvcore total |", "|---|---|---|"] + [
        f"| {name} | {v:,} | {100 * v / total:.2f}% |" for name, v in rows
    ]


def dialects_report_markdown(seed: int = 0) -> str:
    """The dialects page: every dialect side by side on the demo architecture and on one
    uniform sample under each of the paper's budgets at 512 x 512, the share of each op kind,
    the rules and known bugs, and which tool to trust for what.

    Args:
        seed: seed of the budget samples.

    Returns:
        Markdown.
    """
    import numpy as np

    from archtools.budget import BudgetSampler
    from archtools.flops.compare import conventions_table
    from archtools.flops.conventions import GFLOP
    from archtools.space import Arch

    h = w = 512
    archs = [("the demo architecture", Arch.from_compact_id(DEMO_ARCH_ID))]
    for b in PAPER_BUDGETS_GFLOPS:
        s = BudgetSampler(None, b * GFLOP, h, w).sample(1, np.random.default_rng([seed, b]))
        arch = Arch(tuple(int(x) for x in s.masks[0]), int(s.fusions[0]))
        archs.append((f"a uniform sample under {b} GFLOPs (fvcore)", arch))
    lines = [
        "# FLOPs dialects of `fpgnas-v1`",
        "",
        "Generated by `archtools conventions --report reports/flops-dialects.md` "
        "(library: `archtools.bench.flops.dialects_report_markdown`). Every count is analytic "
        "and equals the named tool's own count of the built network to the integer "
        "(`tests/test_dialects.py` runs fvcore, FlopCounterMode, ultralytics-thop, ptflops, "
        "DeepSpeed, calflops and torchinfo live; `tests/test_dialects_recorded.py` checks "
        "thop 0.1.1 against counts recorded by `tests/data/record_thop011.py`). Batch 1, "
        f"{h} x {w}, eval mode, K = 9; samples drawn by `BudgetSampler` (seed {seed}).",
        "",
        "## Which tool to trust for what",
        "",
        "- **Comparing with papers that quote FLOPs of this family (and this project's "
        "budgets):** `fvcore` (1 per multiply-add, batch norm, pooling and resizes counted; "
        "activations and element-wise ops not). `macs` is the pure multiply-add figure.",
        "- **Hardware FLOPs (2 per multiply-add):** `torch` (FlopCounterMode) counts only "
        "convs and matmuls; `deepspeed` adds bias, batch norm, SiLU and pooling but "
        "undercounts `F.interpolate(size=...)`.",
        "- **Training cost:** `torch-train` is FlopCounterMode's figure, which counts the "
        "weight gradient of every depthwise conv `groups` times; use `torch-train-corrected`.",
        "- **Avoid for batch norm:** `thop` counts it twice over (4E); `torchinfo` counts it "
        "per channel (2C), next to nothing.",
        "- **ptflops:** the `aten` backend is conv multiply-adds plus bias; the `pytorch` "
        "backend adds batch norm, SiLU, pooling and resizes (one per output element).",
        "",
    ]
    for title, arch in archs:
        lines += [
            f"## {title[0].upper() + title[1:]}",
            "",
            f"`{arch.compact_id()}` (fusion `{arch.fusion_name}`)",
            "",
            *_dialect_rows(arch, h, w),
            "",
            "Share of each op kind (quantities of the rules, against fvcore's total):",
            "",
            *_share_rows(arch, h, w),
            "",
        ]
    cols, rows, _ = conventions_table()
    lines += [
        "## The rules",
        "",
        "M multiply-adds of a conv, B its bias outputs, E batch-norm input elements, S "
        "activation elements, Pin pooling input elements, Uout upsampling output elements, "
        "C batch-norm channels. `mode`: `both` honours eval and training mode, `eval` always "
        "counts eval mode, `train` counts a training step.",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
        *("| " + " | ".join(str(c).replace("|", "/") for c in r) + " |" for r in rows),
        "",
        "`archtools flops SPEC --compare` prints the same side by side for any spec, with "
        "every difference from fvcore explained per op kind.",
        "",
    ]
    return "\n".join(lines)


def write_dialects_report(path: str | os.PathLike[str], seed: int = 0) -> None:
    """Write :func:`dialects_report_markdown` to ``path`` (atomically)."""
    atomic_write_text(path, dialects_report_markdown(seed))

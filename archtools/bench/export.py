"""``archtools bench export``: every part of the space exported at the presets' sizes, vs PyTorch.

Issue 25's goal: *exported networks equal PyTorch within float32 rounding on every candidate
and fusion, at both presets' sizes*. For each preset (:data:`archtools.space.macro.PRESETS`:
LINEMOD 512x512 with 9 keypoints, SPEED+ 512x768 with 11) every part of
:func:`archtools.deploy.parts.space_parts` (the stem, every candidate of every layer shape, the
adds, the four fusions, the head: one per latency-table key, 242 in all) is exported alone with
the exporter given, run on ONNX Runtime on its seeded random input, and compared with eager
PyTorch under the export check's rule, ``max|ort - torch| <= ATOL + RTOL * max|torch|``
(:data:`archtools.deploy.export.ATOL`, :data:`~archtools.deploy.export.RTOL`). The report
(``reports/export-equality.md`` and ``.json``) lists per preset the parts checked, the worst
relative error and the parts, if any, over the tolerance.

Example:
    >>> rel_err(1e-6, 0.5)
    2e-06
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from archtools.errors import ArchtoolsError
from archtools.flops.machine import load_line
from archtools.io import atomic_write_text

PRESET_NAMES = ("linemod", "speedplus")


def rel_err(max_abs_err: float, scale: float) -> float:
    """The error relative to the output's scale (max |torch|; the error itself for scale 0)."""
    return max_abs_err / scale if scale > 0 else max_abs_err


def check_parts(
    height: int,
    width: int,
    keypoints: int,
    exporter: str = "torchscript",
    opset: int = 18,
    seed: int = 0,
    progress: bool = False,
    keys: set[str] | None = None,
) -> list[dict[str, Any]]:
    """Every part at one size (or those of ``keys``) exported and compared with PyTorch: one row
    per part."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from archtools.deploy.export import ATOL, RTOL
    from archtools.deploy.parts import space_parts
    from archtools.deploy.runtime import onnx_bytes, ort_run, ort_session, torch_threads
    from archtools.flops.latency_table import OVERHEAD_KEY

    rows = []
    with torch_threads(1):
        parts = [p for p in space_parts(height, width, keypoints, seed=seed)
                 if p.key != OVERHEAD_KEY and (keys is None or p.key in keys)]  # fmt: skip
        for part in tqdm(parts, desc=f"{height}x{width}", disable=not progress):
            t0 = time.perf_counter()
            try:
                model, used, _ = onnx_bytes(part.module, part.inputs, exporter=exporter,
                                            opset=opset)  # fmt: skip
                got = ort_run(ort_session(model, 1), part.inputs)[0]
            except Exception as exc:  # the part that failed is the finding
                rows.append(
                    {
                        "part": part.name,
                        "key": part.key,
                        "ok": False,
                        "error": f"{type(exc).__name__}: {str(exc).splitlines()[0]}",
                    }
                )
                continue  # fmt: skip
            with torch.no_grad():
                ref = part.module(*part.inputs).numpy()
            err = float(np.abs(got - ref).max()) if got.shape == ref.shape else float("inf")
            scale = float(np.abs(ref).max())
            rows.append({
                "part": part.name, "key": part.key, "exporter": used,
                "shape": list(ref.shape), "max_abs_err": err, "output_scale": scale,
                "rel_err": rel_err(err, scale), "tolerance": ATOL + RTOL * scale,
                "ok": err <= ATOL + RTOL * scale, "seconds": round(time.perf_counter() - t0, 3),
            })  # fmt: skip
    return rows


def run_export_bench(
    presets: tuple[str, ...] = PRESET_NAMES,
    exporter: str = "torchscript",
    report: str | None = None,
    progress: bool = True,
    sizes: dict[str, tuple[int, int, int]] | None = None,
    keys: set[str] | None = None,
) -> dict[str, Any]:
    """:func:`check_parts` at each preset's size (or ``sizes``: name -> (H, W, K), and ``keys``,
    for tests)."""
    from archtools.flops.machine import machine_info, machine_line
    from archtools.space.macro import get_preset

    if exporter not in ("torchscript", "dynamo"):
        raise ArchtoolsError(f"--exporter must be torchscript or dynamo, got {exporter!r}")
    if sizes is None:
        sizes = {}
        for name in presets:
            p = get_preset(name)
            sizes[name] = (p.height, p.width, p.keypoints)
    t0 = time.perf_counter()
    out: dict[str, Any] = {
        "exporter": exporter,
        "machine_line": machine_line(machine_info("onnxruntime", 1)),
        "presets": {},
    }
    for name, (h, w, k) in sizes.items():
        ts = time.perf_counter()
        rows = check_parts(h, w, k, exporter=exporter, progress=progress, keys=keys)
        ok = [r for r in rows if r.get("max_abs_err") is not None]
        worst = max(ok, key=lambda r: r["rel_err"]) if ok else None
        out["presets"][name] = {
            "height": h, "width": w, "keypoints": k, "parts": len(rows),
            "equal": sum(r["ok"] for r in rows), "failed": [r for r in rows if not r["ok"]],
            "worst": worst, "seconds": round(time.perf_counter() - ts, 1), "rows": rows,
        }  # fmt: skip
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["load"] = load_line()
    if report is not None:
        atomic_write_text(Path(report), markdown(out))
        atomic_write_text(Path(report).with_suffix(".json"), json.dumps(out, indent=1) + "\n")
    return out


def markdown(d: dict[str, Any]) -> str:
    """The report of :func:`run_export_bench`'s data."""
    from archtools.deploy.export import ATOL, RTOL

    lines = [
        "# Every part of the space exported to ONNX, against PyTorch, at the presets' sizes",
        "",
        "Generated by `archtools bench export` (archtools.bench.export).",
        "",
        f"- machine: {d['machine_line']}; load average at the end {d['load']}",
        f"- exporter: {d['exporter']}, opset 18; ONNX Runtime, 1 thread; each part on its seeded "
        "random input (batch 1)",
        f"- rule: max|ort - torch| <= {ATOL:g} + {RTOL:g} x max|torch| (the export check's)",
        f"- whole run: {d['seconds']:.0f} s",
        "",
        "| preset | input | parts | equal | worst relative error | worst part | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, p in d["presets"].items():
        w = p["worst"]
        lines.append(
            f"| {name} | {p['height']}x{p['width']}, K = {p['keypoints']} | {p['parts']} | "
            f"{p['equal']} | {'n/a' if w is None else format(w['rel_err'], '.2e')} | "
            f"{'' if w is None else w['part']} | {p['seconds']} |"
        )
    bad = [(n, r) for n, p in d["presets"].items() for r in p["failed"]]
    lines += ["", "Parts over the tolerance or failing to export: "
              + ("none." if not bad else "")]  # fmt: skip
    for n, r in bad:
        lines.append(f"- {n}: {r['part']}: {r.get('error') or r.get('max_abs_err')}")
    lines.append("")
    return "\n".join(lines)

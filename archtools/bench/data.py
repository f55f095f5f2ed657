"""``archtools bench data``: the training loader's throughput against the search step.

A BOP fixture of 640 x 480 PNGs (the synthetic scenes exported, as LINEMOD's images are) is
read at ``size x size`` crops around the object through the trainers' own path
(:class:`~archtools.search.data.CachedSplit` with :meth:`~archtools.search.data.BatchOrder.
indices`): for 0, 1, 2 workers, images per second of

- **disk**: the PNG decoded, cropped and resized, augmented, heatmaps rendered (no cache);
- **cache**: from the uint8 cache, augmented, heatmaps rendered (a split that fits the cap);
- **plain**: from the cache, unaugmented (the validation batches);

after one warm-up batch (which starts the workers), plus the rate of the check that fills the
cache. Next to it, the search step at the same size: measured (``step_time=True``: the fused
supernet on the CPU, float32, one warm-up and one timed step,
:func:`archtools.bench.search.run_step_bench`) or scaled from :data:`REFERENCE_STEP`; and the
workers a GPU step would need: per step the loader makes one augmented training batch and one
plain validation batch, so ``workers = ceil((B * t_aug + B * t_plain) / T_step)`` with the
per-image times ``t`` of one worker; the GPU step time ``T_step`` was not measured here (no
GPU), the report tabulates it for a range.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from archtools.io import atomic_write_text

GPU_STEP_TIMES = (0.1, 0.25, 0.5, 1.0)
"""Assumed GPU search-step times (s) the report sizes the workers for."""
REFERENCE_STEP: dict[str, Any] = {
    "size": 128,
    "batch": 8,
    "step_s": 2.394,
    "source": "reports/bench-supernet.md (fast supernet, CPU, 2 threads)",
}
"""The measured CPU search step the report scales to its size when it does not measure one
(the supernet's arithmetic, hence the step, grows with the pixels and the batch)."""


def _fixture(root: Path, n: int) -> Path:
    from archtools.data.export import export_bop
    from archtools.data.synthetic import SyntheticDataset

    return export_bop(SyntheticDataset(n, 480, 640, seed=0), root / "lm")


def _rate(split: Any, batch: int, steps: int) -> float:
    from archtools.search.data import BatchOrder

    order = BatchOrder(len(split), batch, seed=0)
    cpu = torch.device("cpu")
    split.batch(order.indices(1), cpu)  # warm-up: starts the workers
    t = time.perf_counter()
    for s in range(2, steps + 2):
        split.batch(order.indices(s), cpu)
    return batch * steps / (time.perf_counter() - t)


def _plain_rate(split: Any, batch: int, steps: int) -> float:
    n = len(split)
    split.batch([i % n for i in range(batch)], torch.device("cpu"))
    t = time.perf_counter()
    for s in range(steps):
        split.batch([(s * batch + i) % n for i in range(batch)], torch.device("cpu"))
    return batch * steps / (time.perf_counter() - t)


def run_data_bench(
    size: int = 512,
    images: int = 96,
    workers: list[int] | None = None,
    batch: int = 8,
    sources: int = 24,
    step_batch: int = 2,
    step_time: bool = False,
) -> dict[str, Any]:
    """Measure the loader (and the search step); see the module docstring."""
    from archtools.bench.supernet import cpu_info
    from archtools.data.loader import SplitItems
    from archtools.data.options import DataConfig
    from archtools.data.splits import open_splits
    from archtools.search.data import CachedSplit

    workers = [0, 1, 2] if workers is None else workers
    steps = max(1, images // batch)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        root = _fixture(Path(tmp), sources)
        opts = DataConfig.model_validate({"dir": str(root), "layout": "bop"})
        sp = open_splits(opts, height=size, width=size, keypoints=9, train_size=1, val_size=1,
                         val_fraction=0.01, data_seed=0)  # fmt: skip
        kw: dict[str, Any] = {"height": size, "width": size, "keypoints": 9}
        for w in workers:
            t = time.perf_counter()
            cached = SplitItems(sp.train, augment=opts.augment, cache_bytes=1 << 40,
                                num_workers=w, **kw)  # fmt: skip
            check = len(sp.train) / (time.perf_counter() - t)
            disk = SplitItems(sp.train, augment=opts.augment, cache_bytes=0, **kw)
            row = {"workers": w, "check_images_per_s": round(check, 1)}
            for name, items in (("disk", disk), ("cache", cached)):
                split = CachedSplit(items, num_workers=w)
                row[f"{name}_images_per_s"] = round(_rate(split, batch, steps), 1)
            row["plain_images_per_s"] = round(_plain_rate(CachedSplit(cached), batch, steps), 1)
            rows.append(row)
    one = next((r for r in rows if r["workers"] == 1), rows[0])
    t_aug, t_plain = 1 / one["cache_images_per_s"], 1 / one["plain_images_per_s"]
    t_disk = 1 / one["disk_images_per_s"]
    need = {
        f"{s:g}": {
            "cached": math.ceil(batch * (t_aug + t_plain) / s),
            "disk": math.ceil(batch * (t_disk + t_plain) / s),
        }
        for s in GPU_STEP_TIMES
    }
    res: dict[str, Any] = {
        "size": size, "batch": batch, "steps": steps, "sources": sources, "loader": rows,
        "per_image_ms_one_worker": {"disk": round(1e3 * t_disk, 2),
                                    "cache": round(1e3 * t_aug, 2),
                                    "plain": round(1e3 * t_plain, 2)},
        "gpu_workers_by_step_s": need, "gpu_workers": need["0.25"]["cached"],
        "cpu": cpu_info(), "torch_threads": torch.get_num_threads(),
    }  # fmt: skip
    if step_time:
        from archtools.bench.search import run_step_bench

        st = run_step_bench(sizes=(size,), steps=1, warmup=1, variants=(("fused", "off"),),
                            batch=step_batch)  # fmt: skip
        r = st["rows"][0]
        res["search_step"] = {"batch": step_batch, "step_s": r["step_s"], "error": r["error"],
                              "threads": st["threads"], "source": "measured"}  # fmt: skip
    else:
        ref = REFERENCE_STEP
        scale = (size / ref["size"]) ** 2 * batch / ref["batch"]
        source = (
            f"scaled from {ref['step_s']} s at {ref['size']}x{ref['size']}, batch "
            f"{ref['batch']} in {ref['source']} by pixels x batch ({scale:g}x)"
        )
        res["search_step"] = {"batch": batch, "step_s": round(ref["step_s"] * scale, 1),
                              "error": None, "threads": 2, "source": source}  # fmt: skip
    return res


def write_data_report(res: dict[str, Any], out: str | Path) -> None:
    """``reports/bench-data.md`` from :func:`run_data_bench`'s result."""
    from archtools.bench.supernet import cpu_line

    size, b = res["size"], res["batch"]
    lines = [
        "# Benchmark: the training loader against the search step",
        "",
        f"Generated by `archtools bench data` on {cpu_line(res['cpu'])}; input {size}x{size}, "
        f"batch {b}, {res['steps']} timed batches after one warm-up per row; a BOP fixture of "
        f"{res['sources']} 640x480 PNGs (synthetic scenes exported), cropped around the object. "
        "The machine is shared with other jobs (2 cores for everyone), so the rates are "
        "indicative; it was run once.",
        "",
        "| workers | disk: decode + crop + augment + heatmaps (img/s) | cache: augment + heatmaps "
        "(img/s) | plain from cache (img/s) | check + cache fill (img/s) |",
        "|---|---|---|---|---|",
    ]
    for r in res["loader"]:
        lines.append(f"| {r['workers']} | {r['disk_images_per_s']} | {r['cache_images_per_s']} "
                     f"| {r['plain_images_per_s']} | {r['check_images_per_s']} |")  # fmt: skip
    pi = res["per_image_ms_one_worker"]
    lines += [
        "",
        f"Per image with one worker: {pi['disk']} ms from disk, {pi['cache']} ms from the cache "
        f"(augmented), {pi['plain']} ms plain (validation). 'plain' is made in the main process "
        "(a list of indices, as the training run's validation loss reads).",
        "",
    ]
    st = res.get("search_step")
    if st:
        if st["step_s"]:
            how = (
                "measured here with `run_step_bench`, 1 warm-up + 1 timed step"
                if st["source"] == "measured"
                else f"not measured at this size: {st['source']}"
            )
            lines.append(
                f"Search step at {size}x{size} (fused supernet, CPU float32, {st['threads']} "
                f"threads, batch {st['batch']}; {how}): **{st['step_s']:.1f} s**, i.e. "
                f"{2 * st['batch'] / st['step_s']:.2f} images/s consumed (a train and a "
                f"validation batch per step); workers that keeps fed: "
                f"{math.ceil(st['batch'] * (pi['cache'] + pi['plain']) / 1e3 / st['step_s'])}."
            )
        else:
            lines.append(f"Search step at {size}x{size}: not measured ({st['error']}).")
        lines.append("")
    lines += [
        f"Workers a GPU search step at {size}x{size} would need (batch {b}: one augmented "
        f"train batch + one validation batch per step; the per-image times of one worker "
        "above; GPU step times assumed, none was measured):",
        "",
        "| GPU step (s) | workers, cached split | workers, split over the cache cap |",
        "|---|---|---|",
    ]
    for s, v in res["gpu_workers_by_step_s"].items():
        lines.append(f"| {s} | {v['cached']} | {v['disk']} |")
    lines.append("")
    atomic_write_text(out, "\n".join(lines))

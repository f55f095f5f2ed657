"""``archtools bench train``: the training recipe's choices measured, and the step's throughput.

**The sweep** (``--part sweep``): the same spec trained by :func:`archtools.search.train_network`
once per variant of the recipe (:data:`VARIANTS`: the default; the MSE target; another heatmap
sigma; another peak learning rate; a constant learning rate, the old recipe; another batch),
each a real run directory, the held-out keypoint error (pixels) and ADD(-S) read from its
``scalars.csv`` at every checkpoint, and the kept weights scored once more on ``--test`` scenes
of the test range (:data:`archtools.data.synthetic.SCENE_RANGES`). The report
(``reports/train-synthetic.md``) has one learning-curve plot (keypoint error against scenes
seen) and a table; variants are compared at the same number of scenes seen.

**The throughput** (``--part throughput``): a bare PyTorch step (the network, AdamW, the KL
loss, clipping; a fixed batch in memory) against :meth:`archtools.search.train.Training.
train_step` on the same network and batch size, timed in turns (``--repeat`` pairs), with the
ratio of medians (bare / archtools: 1 means no overhead).

Example:
    >>> sorted(VARIANTS)[:3]
    ['batch16', 'constant', 'default']
"""

from __future__ import annotations

import csv
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

from archtools.errors import ArchtoolsError
from archtools.io import atomic_write_text

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "mse": {"task_loss": "mse"},
    "sigma2.5": {"heatmap_sigma": 2.5},
    "lr1e-3": {"lr_weights": 1e-3},
    "constant": {"lr_schedule": "constant", "lr_weights": 1e-3},
    "batch16": {"batch_size": 16},
}
"""The recipe's variants: overrides of the defaults of :class:`~archtools.search.config.
TrainConfig` (``default`` is the recipe itself; ``constant`` the recipe before it)."""


def parse_variants(text: str) -> list[str]:
    """Comma-separated variant names, checked.

    Raises:
        ArchtoolsError: an unknown variant (the valid ones named).

    Example:
        >>> parse_variants("default,mse")
        ['default', 'mse']
    """
    names = [t.strip() for t in text.split(",") if t.strip()]
    for n in names:
        if n not in VARIANTS:
            raise ArchtoolsError(f"unknown variant {n!r} (valid: {', '.join(VARIANTS)})")
    if not names:
        raise ArchtoolsError("give at least one variant")
    return names


def _curve(run: Path) -> list[dict[str, float]]:
    with (run / "scalars.csv").open() as f:
        rows = [r for r in csv.DictReader(f) if r.get("kp_err_px")]
    return [
        {"step": int(r["step"]), "kp_err_px": float(r["kp_err_px"]),
         "add_s": float(r["add_s"]) if r["add_s"] else float("nan"),
         "loss_val": float(r["loss_val"])}
        for r in rows
    ]  # fmt: skip


def run_train_sweep(
    spec_path: str | Path,
    out_dir: str | Path,
    *,
    variants: list[str],
    steps: int,
    batch_size: int,
    checkpoint_every: int,
    val_size: int = 100,
    test: int = 200,
    threads: int = 1,
    extra_runs: tuple[Path, ...] = (),
) -> dict[str, Any]:
    """Train ``spec_path`` once per variant into ``out_dir/<variant>`` (module docstring).

    A variant whose run directory already holds a finished run is read, not trained again.
    ``extra_runs`` are finished ``archtools train`` runs of the same spec (e.g. a longer one)
    read and scored the same way; their settings come from their own ``run.json``.
    """
    from archtools.bench.supernet import cpu_info, cpu_line
    from archtools.data.synthetic import SCENE_RANGES, SyntheticDataset
    from archtools.pose.evaluate import evaluate
    from archtools.pose.model import heatmap_fn, load_network
    from archtools.search import build_train_config, train_network
    from archtools.spec import load_spec

    spec = load_spec(spec_path)
    h, w, k = spec.input.height, spec.input.width, spec.keypoints
    scenes = list(SyntheticDataset(test, h, w, k, 0, SCENE_RANGES["test"]))
    results = []
    for name in variants:
        run = Path(out_dir) / name
        over = {"steps": steps, "batch_size": batch_size, "checkpoint_every": checkpoint_every,
                "val_size": val_size, "num_threads": threads, "progress": False,
                **VARIANTS[name]}  # fmt: skip
        cfg = build_train_config({"resolution": [h, w], "keypoints": k}, over)
        t0 = time.perf_counter()
        done = (run / "run.json").is_file() and json.loads((run / "run.json").read_text()).get(
            "status"
        ) == "complete"
        if not done:
            train_network(spec, cfg, run, restart=run.exists())
        wall = time.perf_counter() - t0
        net, info = load_network(spec, run / "model.pt")
        final = evaluate(heatmap_fn(net), scenes, kind=info["outputs"] or "logits").summary()
        summary = json.loads((run / "run.json").read_text())
        results.append({
            "variant": name, "overrides": VARIANTS[name], "batch_size": cfg.batch_size,
            "steps": steps, "curve": _curve(run), "best": summary.get("best"),
            "test_kp_err_px": final["keypoint_error_px"], "test_add_s": final["add_s_accuracy"],
            "wall_s": round(wall if not done else float(summary.get("wall_s", 0.0)), 1),
            "s_per_step": round(float(summary.get("wall_s", 0.0)) / max(1, steps), 4),
        })  # fmt: skip
    for run in extra_runs:
        summary = _finished(run)
        recipe = summary.get("recipe", {})
        net, info = load_network(spec, run / "model.pt")
        final = evaluate(heatmap_fn(net), scenes, kind=info["outputs"] or "logits").summary()
        steps_done = int(summary.get("steps_done", 0))
        results.append({
            "variant": run.name, "overrides": {"run": str(run), **{k: recipe.get(k) for k in (
                "lr_schedule", "lr_peak", "task_loss", "heatmap_sigma")}},
            "batch_size": int(recipe.get("batch_size", 0)), "steps": steps_done,
            "curve": _curve(run), "best": summary.get("best"),
            "test_kp_err_px": final["keypoint_error_px"], "test_add_s": final["add_s_accuracy"],
            "wall_s": float(summary.get("wall_s", 0.0)),
            "s_per_step": round(float(summary.get("wall_s", 0.0)) / max(1, steps_done), 4),
        })  # fmt: skip
    return {"spec": str(spec_path), "compact_id": spec.compact_id(), "input": [h, w],
            "test_scenes": test, "val_scenes": val_size, "threads": threads,
            "cpu": cpu_line(cpu_info()), "results": results}  # fmt: skip


def _finished(run: Path) -> dict[str, Any]:
    """``run.json`` of a finished training run.

    Raises:
        ArchtoolsError: not a finished ``archtools train`` run.
    """
    try:
        summary = json.loads((run / "run.json").read_text())
    except (OSError, ValueError):
        raise ArchtoolsError("not a training run directory (no readable run.json)",
                             where=str(run)) from None  # fmt: skip
    if not isinstance(summary, dict) or summary.get("status") != "complete":
        raise ArchtoolsError("the training run has not finished", where=str(run))
    if not (run / "model.pt").is_file():
        raise ArchtoolsError("the training run has no model.pt", where=str(run))
    return summary


def run_throughput(
    spec_path: str | Path, *, batch_size: int = 8, steps: int = 5, repeat: int = 3,
    threads: int = 1, options: tuple[str, ...] = ("channels_last",),
) -> dict[str, Any]:  # fmt: skip
    """Seconds per step: a bare PyTorch loop, ``Training.train_step`` with the defaults, and with
    each of ``options`` (``channels_last``, ``compile``) on, timed in turns (module docstring).
    """
    import tempfile

    import torch

    from archtools.bench.supernet import cpu_info, cpu_line
    from archtools.nn.network import build_network
    from archtools.search import build_train_config
    from archtools.search.objective import heatmap_loss
    from archtools.search.runtime import Runtime
    from archtools.search.train import Training
    from archtools.spec import load_spec

    for o in options:
        if o not in ("channels_last", "compile"):
            raise ArchtoolsError(f"unknown option {o!r} (valid: channels_last, compile)")
    torch.set_num_threads(threads)
    spec = load_spec(spec_path)
    h, w, k = spec.input.height, spec.input.width, spec.keypoints
    total = (steps + 1) * repeat + 2
    torch.manual_seed(0)
    net = build_network(spec)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    x = torch.randn(batch_size, 3, h, w)
    times: dict[str, list[float]] = {"bare": [], "archtools": [], **{o: [] for o in options}}
    compile_s = None
    with tempfile.TemporaryDirectory() as tmp:
        rt = Runtime.create("cpu", "off")
        runs: dict[str, Training] = {}
        for name in ["archtools", *options]:
            over = {"steps": total, "batch_size": batch_size, "checkpoint_every": 10**6,
                    "val_size": 2, "num_threads": threads, "progress": False, "device": "cpu"}
            if name != "archtools":
                over[name] = True
            cfg = build_train_config({"resolution": [h, w], "keypoints": k}, over)
            runs[name] = Training(spec, cfg, Path(tmp) / name, rt, False)
        _, y, wt = runs["archtools"].train.batch(runs["archtools"].order.indices(1), rt.device)

        def bare() -> None:
            opt.zero_grad(set_to_none=True)
            loss = heatmap_loss(net(x), y, wt, "kl")
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            float(loss.detach())

        bare()
        for name, tr in runs.items():  # warm-up (compile happens here)
            t0 = time.perf_counter()
            tr.train_step(1)
            if name == "compile":
                compile_s = round(time.perf_counter() - t0, 1)
        s = 1
        for _ in range(repeat):
            for _ in range(steps):
                s += 1
                t0 = time.perf_counter()
                bare()
                times["bare"].append(time.perf_counter() - t0)
                for name, tr in runs.items():
                    t0 = time.perf_counter()
                    tr.train_step(s)
                    times[name].append(time.perf_counter() - t0)
        for tr in runs.values():
            tr.close_outputs()
            tr.lock.release()
        rt.close()
    med = {k: statistics.median(v) for k, v in times.items()}
    return {"spec": str(spec_path), "batch_size": batch_size, "threads": threads,
            "bare_s": round(med["bare"], 4), "archtools_s": round(med["archtools"], 4),
            "ratio": round(med["bare"] / med["archtools"], 3),
            "options": {o: {"s": round(med[o], 4),
                            "vs_default": round(med["archtools"] / med[o], 3)} for o in options},
            "compile_s": compile_s, "pairs": len(times["bare"]),
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "cpu": cpu_line(cpu_info())}  # fmt: skip


def _plot(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in res["results"]:
        xs = [p["step"] * r["batch_size"] for p in r["curve"]]
        ax.plot(xs, [p["kp_err_px"] for p in r["curve"]], marker="o", ms=3, label=r["variant"])
    centre = res.get("centre_px")
    if centre is not None:
        ax.axhline(centre, color="grey", ls="--", lw=1, label="centre guess")
    ax.set_xlabel("scenes seen")
    ax.set_ylabel("validation keypoint error (px)")
    ax.set_title(f"training recipe, {res['input'][0]}x{res['input'][1]}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def write_train_report(res: dict[str, Any], path: str | Path) -> list[Path]:
    """``path`` (Markdown), its learning-curve PNG and the figures as JSON beside it."""
    import numpy as np

    from archtools.data.synthetic import SCENE_RANGES, SyntheticDataset
    from archtools.pose.evaluate import evaluate_keypoints

    p = Path(path)
    h, w = res["input"]
    scenes = list(SyntheticDataset(res["test_scenes"], h, w, 9, 0, SCENE_RANGES["test"]))
    centre = np.tile([(w - 1) / 2.0, (h - 1) / 2.0], (9, 1))
    res["centre_px"] = evaluate_keypoints(scenes, [centre] * len(scenes)).summary()[
        "keypoint_error_px"
    ]
    png = p.with_suffix(".png")
    _plot(res, png)
    lines = [
        f"# The training recipe, measured ({h}x{w}, synthetic scenes)",
        "",
        f"Regenerated by `{res.get('command') or 'archtools bench train --part sweep'}` "
        "(figures below as measured; the run directories stay local: a finished run is read, "
        "not trained again).",
        "",
        f"- {res['cpu']}; {res['threads']} thread(s) per run.",
        f"- spec `{res['compact_id']}`; validation: {res['val_scenes']} scenes of the "
        f"validation range; test: {res['test_scenes']} scenes of the test range; centre guess "
        f"on the test scenes: {res['centre_px']:.2f} px.",
        "",
        f"![learning curves]({png.name})",
        "",
        "| variant | overrides | batch | steps | scenes seen | best val px (step) | test px "
        "| test ADD(-S) | s/step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["results"]:
        best = r["best"] or {}
        over = ", ".join(f"{k}={v}" for k, v in r["overrides"].items()) or "(the recipe)"
        lines.append(
            f"| {r['variant']} | {over} | {r['batch_size']} | {r['steps']} | "
            f"{r['steps'] * r['batch_size']} | {best.get('kp_err_px', float('nan')):.2f} "
            f"({best.get('step', '-')}) | {r['test_kp_err_px']:.2f} | {r['test_add_s']:.3f} | "
            f"{r['s_per_step']:.3f} |"
        )
    tp_path = p.with_name(p.stem + "-throughput.json")
    if tp_path.is_file():
        tp = json.loads(tp_path.read_text())
        lines += [
            "", "## Throughput: a bare PyTorch step against `archtools train`'s", "",
            f"`archtools bench train --part throughput` ({tp['cpu']}; batch {tp['batch_size']}, "
            f"{tp['threads']} thread(s), {tp['pairs']} steps of each timed in turns; figures in "
            f"`{tp_path.name}`): bare {tp['bare_s']} s, archtools {tp['archtools_s']} s per step, "
            f"ratio bare / archtools **{tp['ratio']}**"
            + (f" (load average {tp['load_avg_1min']} at the end)." if "load_avg_1min" in tp
               else " (measured on the shared machine; its load was not recorded)."),
        ]  # fmt: skip
        for name, v in tp.get("options", {}).items():
            extra = f" (compiling took {tp['compile_s']} s)" if name == "compile" else ""
            lines.append(f"- `{name}: true`: {v['s']} s per step, {v['vs_default']}x the "
                         f"default's speed{extra}.")  # fmt: skip
    lines += [
        "", "How to read it: compare runs at the same number of scenes seen (the plot's x axis);",
        "each run is one seed, so a difference smaller than the seed-to-seed spread of the same",
        "recipe (the committed study's std per arm, `reports/study-synthetic/`) is not resolved;",
        "a one-cycle run's last checkpoints are taken at a learning rate near 0.",
    ]  # fmt: skip
    lines += ["", "Validation keypoint error (px) at each checkpoint:", ""]
    for r in res["results"]:
        pts = ", ".join(f"{c['step']}: {c['kp_err_px']:.2f}" for c in r["curve"])
        lines.append(f"- {r['variant']}: {pts}")
    if res.get("notes"):
        lines += ["", *res["notes"]]
    atomic_write_text(p, "\n".join(lines) + "\n")
    js = p.with_suffix(".json")
    atomic_write_text(js, json.dumps(res, indent=2) + "\n")
    return [p, png, js]

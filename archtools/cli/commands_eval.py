"""``archtools eval``: 6DoF pose accuracy of a network on synthetic, BOP or SPEED+ data.

Thin: open the data set (:func:`archtools.data.layouts.open_layout`), load the network
(:mod:`archtools.pose.model`, torch imported inside the command), run
:func:`archtools.pose.evaluate.evaluate`, print per-object and mean ADD(-S) accuracy (synthetic,
BOP) or the SPEED+ scores (speedplus) through the output helper.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer

from archtools.cli.common import ARCH_STEP_OPTION, FORMAT_OPTION, architecture
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError, unknown_name

LAYOUT_HELP = "Data layout: synthetic (DIR/synthetic.json), bop or speedplus."
SPLIT_HELP = "BOP split folder (default: the only one) or SPEED+ split JSON (default validation)."
OUTPUTS_HELP = (
    "What the network outputs: logits (KL-trained, spatially softmaxed) or heatmap "
    "(MSE-trained). Default: the checkpoint's 'outputs' entry, else logits."
)


def _check_choice(value: str, valid: tuple[str, ...], flag: str) -> str:
    if value not in valid:
        raise unknown_name(flag.lstrip("-"), value, valid, where=flag)
    return value


def _tables(result: Any, layout: str) -> tuple[list[Table], list[tuple[str, str]]]:
    summ = result.summary()
    per = result.per_object()
    if layout == "speedplus":
        cols = ["object", "n", "failures", "e_t (m)", "e_t / |t|", "e_q (deg)", "e_pose"]
        rows = [
            [o, v["n"], v["failures"], v["e_t"], v["e_t_norm"], v["e_q_deg"], v["e_pose"]]
            for o, v in per.items()
        ]
        head = [("SPEED+ score (mean e_pose)", f"{summ['e_pose']:.5g}")]
    else:
        cols = ["object", "n", "failures", "ADD(-S) acc", "mean ADD(-S)", "kp error (px)"]
        rows = [
            [o, v["n"], v["failures"], v["add_s_accuracy"], v["add_mean"], v["keypoint_error_px"]]
            for o, v in per.items()
        ]
        head = [
            ("ADD(-S) accuracy, mean over objects", f"{summ['mean_object_accuracy']:.4f}"),
            ("ADD(-S) accuracy, all samples", f"{summ['add_s_accuracy']:.4f}"),
        ]
    return [Table(cols, rows, title="per object")], head


app = typer.Typer()
"""The commands of this module (``eval``), added to the main app by ``cli.main``."""


@app.command("eval")
def eval_cmd(
    spec: Path = typer.Argument(
        ...,
        help="The network's spec file, or a run directory (its final_spec.json).",
        show_default=False,
    ),
    weights: Path | None = typer.Option(
        None, "--weights", "-w", help="Checkpoint ({'state_dict': ..., 'spec': ...})."
    ),
    data: Path | None = typer.Option(
        None, "--data", "-d", show_default=False,
        help="Data directory (none: --n synthetic scenes of the test range, default 200, which "
        "no training or validation draws; archtools.data.synthetic.SCENE_RANGES).",
    ),
    layout: str = typer.Option("synthetic", "--layout", "-l", help=LAYOUT_HELP),
    n: int | None = typer.Option(None, "--n", "-n", help="Evaluate at most N samples."),
    split: str | None = typer.Option(None, "--split", help=SPLIT_HELP),
    objects: list[int] | None = typer.Option(
        None, "--object", help="BOP: evaluate this object id (repeatable; default: all)."
    ),
    outputs: str | None = typer.Option(None, "--outputs", help=OUTPUTS_HELP),
    decode: str = typer.Option("argmax", "--decode", help="argmax or soft_argmax."),
    pnp: str = typer.Option("epnp", "--pnp", help="PnP solver: epnp or sqpnp."),
    ransac: bool = typer.Option(False, "--ransac", help="RANSAC PnP."),
    threshold: float = typer.Option(0.1, "--threshold", help="ADD(-S) threshold x diameter."),
    batch_size: int = typer.Option(8, "--batch-size", "-b", help="Images per forward pass."),
    device: str = typer.Option("auto", "--device", help="auto, cpu or cuda."),
    backend: str = typer.Option(
        "torch", "--backend", help="torch (on --device) or onnxruntime (the network exported "
        "to ONNX and run by ONNX Runtime on the CPU; needs the deploy extra).",
    ),
    random_init: bool = typer.Option(
        False, "--random-init", help="No checkpoint: a seeded random network (a baseline)."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of --random-init."),
    records: bool = typer.Option(False, "--records", help="Per-sample records in JSON."),
    step: int | None = ARCH_STEP_OPTION,
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Pose accuracy of a network: ADD(-S) per object and mean, or SPEED+ scores."""
    from archtools.data.layouts import POSE_LAYOUTS, open_layout
    from archtools.pose.decode import KINDS
    from archtools.pose.pnp import PNP_METHODS

    _check_choice(layout, POSE_LAYOUTS, "--layout")
    _check_choice(backend, ("torch", "onnxruntime"), "--backend")
    _check_choice(decode, ("argmax", "soft_argmax"), "--decode")
    _check_choice(pnp, PNP_METHODS, "--pnp")
    if outputs is not None:
        _check_choice(outputs, KINDS, "--outputs")
    if (weights is None) == (not random_init):
        raise ArchtoolsError(
            "give --weights CKPT, or --random-init for an untrained baseline (not both)",
            where="--weights",
        )
    if batch_size < 1:
        raise ArchtoolsError(f"must be >= 1, got {batch_size}", where="--batch-size")
    arch = architecture(spec, step)
    h, w, k = arch.input.height, arch.input.width, arch.keypoints
    if data is None:
        from archtools.data.synthetic import SCENE_RANGES, SyntheticDataset

        if layout != "synthetic":
            raise ArchtoolsError(f"--layout {layout} needs --data DIR", where="--data")
        if n is not None and n < 1:
            raise ArchtoolsError(f"must be >= 1, got {n}", where="--n")
        first = SCENE_RANGES["test"]
        dataset: Any = SyntheticDataset(200 if n is None else n, h, w, k, 0, first)
    else:
        dataset = open_layout(layout, data, height=h, width=w, keypoints=k, split=split,
                              limit=n, obj_ids=objects or None)  # fmt: skip
    if len(dataset) == 0:
        raise ArchtoolsError("no samples to evaluate", where=str(data))

    import torch
    from tqdm import tqdm

    from archtools.pose.evaluate import evaluate
    from archtools.pose.model import heatmap_fn, load_network

    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    _check_choice(dev, ("cpu", "cuda"), "--device")
    net, info = load_network(arch, weights, device=dev, seed=seed)
    kind = outputs or info["outputs"] or "logits"
    with tqdm(total=len(dataset), desc="eval", unit="img", file=sys.stderr,
              disable=not sys.stderr.isatty()) as bar:  # fmt: skip
        if backend == "onnxruntime":
            from archtools.deploy.runtime import onnx_heatmap_fn

            fn = onnx_heatmap_fn(net, h, w, threads=torch.get_num_threads())
        else:
            fn = heatmap_fn(net, dev)
        result = evaluate(
            fn, dataset, batch_size=batch_size,
            decode=decode, kind=kind, pnp_method=pnp, ransac=ransac,  # type: ignore[arg-type]
            threshold=threshold, progress=lambda done: bar.update(done - bar.n),
        )  # fmt: skip
    settings = {
        "spec": str(spec), "compact_id": arch.compact_id(), "weights": info["weights"],
        "random_init_seed": seed if random_init else None, "data": str(data),
        "layout": layout, "split": split, "objects": objects or None, "input": [h, w],
        "keypoints": k, "outputs": kind,
        "decode": decode, "pnp": pnp, "ransac": ransac, "threshold": threshold,
        "device": dev, "backend": backend,
    }  # fmt: skip
    payload = result.as_dict()
    if not records:
        payload.pop("records")
    tables, head = _tables(result, layout)
    summ = result.summary()
    summary = [
        ("network", f"{arch.name} ({info['weights'] or f'random init, seed {seed}'})"),
        ("data", f"{layout} {data} ({summ['n']} samples, {h}x{w}, K = {k})"),
        *head,
        ("PnP failures", str(summ["failures"])),
    ]
    emit(Output(data={"settings": settings, **payload}, tables=tables, summary=summary), fmt)

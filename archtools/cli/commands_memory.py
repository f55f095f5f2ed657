"""``archtools memory [SPEC | --supernet]``: the analytic memory of a training step, and a plan.

Parameters, gradients, AdamW state, buffers and the saved activations part by part
(:mod:`archtools.flops.memory`); with ``--device-memory`` the plan of
:mod:`archtools.flops.memplan` (which layers to recompute, refused when nothing fits).
Torch is not imported, but for ``--impl fused``: the fused supernet's kept tensors are counted
in two small training forward passes on the CPU (:func:`archtools.search.memory.fused_memory`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from archtools.cli.common import FORMAT_OPTION
from archtools.cli.output import Format, Output, Table, emit
from archtools.errors import ArchtoolsError

MIB = 2**20
GIB = 2**30


app = typer.Typer()
"""The commands of this module (``memory``), added to the main app by ``cli.main``."""


@app.command("memory")
def memory_command(
    spec: Path | None = typer.Argument(
        None, help="Discrete architecture spec (JSON); omit with --supernet.", exists=True
    ),
    supernet: bool = typer.Option(
        False, "--supernet", help="The all-candidates supernet (weighted sums) instead."
    ),
    resolution: str | None = typer.Option(
        None, "--resolution", help="Input HxW (default: the spec's, or 512x512)."
    ),
    batch_size: int = typer.Option(16, "--batch-size", "-b", help="Images per step (per GPU)."),
    impl: str = typer.Option(
        "naive", "--impl", help="naive (modelled) or fused (--supernet: its kept tensors "
        "counted at batches 2 and 3 on the CPU, extended to the batch)."
    ),
    activations: str = typer.Option(
        "lean", "--activations", help="The fused layers' mode (the naive layers ignore it)."
    ),
    amp: str = typer.Option("off", "--amp", help="Autocast: off, bf16 or fp16."),
    device_memory: float | None = typer.Option(
        None,
        "--device-memory",
        help="Device memory in GiB: plan the recomputation, refuse a batch that cannot fit.",
    ),
    fmt: Format = FORMAT_OPTION,
) -> None:
    """Memory of a training step: parameters, gradients, optimiser, saved activations, plan."""
    from archtools.flops.memplan import plan_memory
    from archtools.space.macro import parse_resolution

    if (spec is None) == (not supernet):
        raise ArchtoolsError("give a SPEC file or --supernet (one of the two)")
    arch, keypoints = None, 9
    h, w = 512, 512
    if spec is not None:
        from archtools.spec import load_spec

        s = load_spec(spec)
        arch, keypoints, h, w = s.to_arch(), s.keypoints, s.input.height, s.input.width
    if resolution:
        h, w = parse_resolution(resolution)
    if device_memory is not None and device_memory <= 0:
        raise ArchtoolsError(f"--device-memory must be > 0 GiB, got {device_memory}")
    device = None if device_memory is None else int(device_memory * GIB)
    if impl == "fused" and supernet:
        _fused(h, w, batch_size, keypoints, amp, activations, device, fmt)
        return
    del activations  # recorded by the fused layers only; the naive model does not use it
    plan = plan_memory(
        h, w, batch_size, device_bytes=device, keypoints=keypoints, arch=arch, amp=amp, impl=impl
    )
    data = plan.as_dict()
    rows = [[name, b / MIB, "yes" if name in plan.recompute else ""]
            for name, b in data["layers"].items()]  # fmt: skip
    summary = [
        ("parameters", f"{data['param_count']:,} ({data['param_bytes'] / MIB:,.1f} MiB)"),
        ("gradients", f"{data['grad_bytes'] / MIB:,.1f} MiB"),
        ("optimizer (AdamW)", f"{data['optimizer_bytes'] / MIB:,.1f} MiB"),
        ("buffers", f"{data['buffer_bytes'] / MIB:,.1f} MiB"),
        ("saved activations", f"{data['saved_activation_bytes'] / GIB:,.2f} GiB"),
        ("total", f"{data['total_bytes'] / GIB:,.2f} GiB"),
    ]
    if device is not None:
        summary += [
            ("recompute", ", ".join(plan.recompute) or "nothing"),
            ("planned total", f"{plan.total_bytes / GIB:,.2f} GiB of {device_memory:g} GiB"),
        ]
    plan.check_fits()
    title = f"saved activations, {h}x{w}, batch {batch_size}, amp {amp}"
    table = Table(["part", "saved MiB", "recomputed"], rows, title=title)
    emit(Output(data=data, tables=[table], summary=summary), fmt)


def _fused(
    h: int, w: int, batch: int, keypoints: int, amp: str, activations: str,
    device: int | None, fmt: Format,
) -> None:  # fmt: skip
    """``--supernet --impl fused``: the counted estimate."""
    from archtools.search.memory import fused_memory

    data = fused_memory(h, w, batch, keypoints=keypoints, amp=amp, activations=activations,
                        device_bytes=device)  # fmt: skip
    if not data["modelled"]:
        emit(Output(data=data, summary=[("not counted", data["why"])]), fmt)
        return
    counted = ", ".join(f"batch {b}: {n / MIB:,.1f} MiB" for b, n in
                        zip(data["measured_batches"], data["measured_saved_bytes"], strict=True))
    summary = [
        ("parameters, gradients, AdamW, buffers", f"{data['state_bytes'] / MIB:,.1f} MiB"),
        ("kept for the backward pass (counted)", counted),
        ("saved activations", f"{data['saved_activation_bytes'] / GIB:,.2f} GiB (batch "
                              f"{batch}, {data['per_sample_bytes'] / MIB:,.1f} MiB a sample)"),
        ("total", f"{data['total_bytes'] / GIB:,.2f} GiB"),
    ]  # fmt: skip
    if device is not None and not data["fits"]:
        raise ArchtoolsError(
            f"batch {batch} does not fit: the fused step needs about "
            f"{data['total_bytes'] / GIB:.2f} GiB, more than {data['usable']:.0%} of "
            f"{device / GIB:.2f} GiB",
            where="--batch-size",
        )
    emit(Output(data=data, summary=summary), fmt)

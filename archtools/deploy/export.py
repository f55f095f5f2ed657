"""Export a spec's network to ONNX (or TorchScript), checked against PyTorch.

:func:`export_spec` builds the discrete network of a spec (a checkpoint's weights, else a seeded
initialisation), exports it with ``torch.onnx.export(dynamo=True)`` at opset >= 17 (falling back
to the TorchScript-based exporter when dynamo fails, and saying so), writes the spec's compact
id, FLOPs, params and resolution into the model's metadata, and checks ONNX Runtime's output
against eager PyTorch on a random input: ``max |ort - torch| <= ATOL + RTOL * max |torch|``.
The file is written only after the check passed. When an export fails, each part of the
network (stem, every layer's candidates one by one, each layer, the fusion, the head) is
exported alone and the error names the first that fails.

Example:
    >>> import tempfile, os
    >>> from archtools.space import Arch
    >>> from archtools.spec import ArchSpec
    >>> spec = ArchSpec.from_arch(Arch((1 << 18,) * 16, 0), height=32, width=32)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     r = export_spec(spec, os.path.join(d, "net.onnx"), exporter="torchscript")
    >>> r.check is not None and r.check.ok, r.metadata["archtools.resolution"]
    (True, '32x32')
"""

from __future__ import annotations

import io
import json
import os
import time
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from archtools.deploy.parts import network_parts
from archtools.deploy.runtime import (
    DEFAULT_OPSET,
    first_line,
    onnx_bytes,
    onnxruntime_installed,
    ort_run,
    ort_session,
    quiet_export,
)
from archtools.errors import ArchtoolsError, ArchtoolsFailure, unknown_name
from archtools.flops import arch_cost
from archtools.io import atomic_write_bytes
from archtools.nn import Network
from archtools.pose.model import load_network
from archtools.spec import ArchSpec

FORMATS: tuple[str, ...] = ("onnx", "torchscript")
MIN_OPSET = 17
ATOL = 1e-5
RTOL = 1e-4
"""The check's tolerance: float32 rounding accumulated over ~50 layers of a random network stays
well inside ``1e-5 + 1e-4 * max |output|`` (measured errors are ~1e-6 relative)."""
INPUT_NAME, OUTPUT_NAME = "image", "heatmaps"


@dataclass(frozen=True)
class CheckResult:
    """The exported model against eager PyTorch on one random input."""

    runtime: str
    max_abs_err: float
    output_scale: float
    tolerance: float

    @property
    def ok(self) -> bool:
        """Whether the error is within the tolerance."""
        return self.max_abs_err <= self.tolerance

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        return {"runtime": self.runtime, "max_abs_err": self.max_abs_err,
                "output_scale": self.output_scale, "tolerance": self.tolerance,
                "rule": f"max|err| <= {ATOL:g} + {RTOL:g} * max|torch|", "ok": self.ok}  # fmt: skip


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_spec` wrote."""

    path: str
    format: str
    exporter: str
    opset: int | None
    metadata: dict[str, str]
    check: CheckResult | None
    seconds: float
    size_bytes: int
    fallback: str | None = None
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON."""
        return {
            "path": self.path, "format": self.format, "exporter": self.exporter,
            "opset": self.opset, "metadata": self.metadata, "seconds": round(self.seconds, 2),
            "size_bytes": self.size_bytes, "dynamo_fallback": self.fallback,
            "check": None if self.check is None else self.check.as_dict(),
        }  # fmt: skip


def metadata_for(
    spec: ArchSpec,
    height: int,
    width: int,
    batch: int,
    weights: str | None,
    exporter: str,
    seed: int = 0,
) -> dict[str, str]:
    """The metadata written into an exported model (all values strings, as ONNX stores them)."""
    from archtools import __version__

    cost = arch_cost(spec.to_arch(), height, width, spec.keypoints)
    return {
        "archtools.version": str(__version__),
        "archtools.space": spec.space,
        "archtools.compact_id": spec.compact_id(),
        "archtools.spec_name": spec.name,
        "archtools.resolution": f"{height}x{width}",
        "archtools.input": f"{batch}x3x{height}x{width}",
        "archtools.keypoints": str(spec.keypoints),
        "archtools.flops": str(cost.total_flops),
        "archtools.flops_convention": cost.convention,
        "archtools.gflops": f"{cost.total_flops / 1e9:.6f}",
        "archtools.params": str(cost.total_params),
        "archtools.weights": weights or f"seeded initialisation (seed {seed})",
        "archtools.exporter": exporter,
    }


def _diagnose(net: Network, x: Tensor, exporter: str, opset: int, whole: str) -> str:
    """Export each part alone; name the first that fails."""
    for part in network_parts(net, x, split_layers=True):
        try:
            onnx_bytes(part.module, part.inputs, exporter=exporter, opset=opset)
        except Exception as exc:
            return f"{part.name}: {first_line(exc)}"
    return f"the whole network (every part exports alone): {whole}"


def check_onnx(model: bytes, net: nn.Module, x: Tensor) -> CheckResult:
    """ONNX Runtime's output of ``model`` against ``net(x)`` (eager, no grad)."""
    with torch.no_grad():
        ref = net(x).numpy()
    got = ort_run(ort_session(model, 1), (x,))[0]
    if got.shape != ref.shape:
        raise ArchtoolsFailure(f"ONNX output shape {got.shape} != PyTorch's {ref.shape}")
    scale = float(abs(ref).max())
    return CheckResult("onnxruntime", float(abs(got - ref).max()), scale, ATOL + RTOL * scale)


def _add_metadata(model: bytes, meta: dict[str, str]) -> bytes:
    import onnx

    proto = onnx.load_from_string(model)
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    return bytes(proto.SerializeToString())


def read_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """The metadata of an exported ONNX file."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props}


def _torchscript(net: Network, x: Tensor, meta: dict[str, str]) -> tuple[bytes, CheckResult]:
    with quiet_export(), torch.no_grad():
        traced = torch.jit.trace(net, (x,), check_trace=False)
    buf = io.BytesIO()
    with quiet_export():  # torch.jit.save and load warn that they are deprecated
        torch.jit.save(traced, buf, _extra_files={"archtools.json": json.dumps(meta)})
        data = buf.getvalue()
        loaded = torch.jit.load(io.BytesIO(data))
    with torch.no_grad():
        ref, got = net(x), loaded(x)
    scale = float(ref.abs().max())
    err = float((got - ref).abs().max())
    return data, CheckResult("torchscript", err, scale, ATOL + RTOL * scale)


def export_network(
    net: Network,
    spec: ArchSpec,
    out: str | os.PathLike[str],
    *,
    height: int,
    width: int,
    fmt: str = "onnx",
    batch: int = 1,
    dynamic_batch: bool = False,
    check: bool | None = None,
    exporter: str = "auto",
    opset: int = DEFAULT_OPSET,
    weights: str | None = None,
    seed: int = 0,
) -> ExportResult:
    """Export a built network of ``spec`` (see :func:`export_spec`)."""
    if fmt not in FORMATS:
        raise unknown_name("format", fmt, FORMATS, where="--format")
    if opset < MIN_OPSET:
        raise ArchtoolsError(f"opset must be >= {MIN_OPSET}, got {opset}", where="--opset")
    if batch < 1:
        raise ArchtoolsError(f"batch size must be >= 1, got {batch}", where="--batch-size")
    t0 = time.perf_counter()
    net = net.eval()
    x = torch.randn(batch, 3, height, width, generator=torch.Generator().manual_seed(seed))
    if fmt == "torchscript":
        meta = metadata_for(spec, height, width, batch, weights, "torch.jit.trace", seed)
        data, res = _torchscript(net, x, meta)
        used, fallback = "torch.jit.trace", None
    else:
        if check is None:
            check = onnxruntime_installed()
        try:
            model, used, fallback = onnx_bytes(
                net, (x,), exporter=exporter, opset=opset, input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME], dynamic_batch=dynamic_batch,
            )  # fmt: skip
        except ArchtoolsError:
            raise
        except Exception as exc:
            last = "torchscript" if exporter == "auto" else exporter
            where = _diagnose(net, x, last, opset, first_line(exc))
            raise ArchtoolsFailure(f"ONNX export ({last}) failed in {where}") from None
        meta = metadata_for(spec, height, width, batch, weights, used, seed)
        data = _add_metadata(model, meta)
        res = check_onnx(data, net, x) if check else None  # type: ignore[assignment]
    if res is not None and not res.ok:
        raise ArchtoolsFailure(
            f"exported model differs from PyTorch: max |err| {res.max_abs_err:.3g} > tolerance "
            f"{res.tolerance:.3g} (output scale {res.output_scale:.3g}); nothing written"
        )
    atomic_write_bytes(out, data)
    return ExportResult(
        str(out), fmt, used, opset if fmt == "onnx" else None, meta, res,
        time.perf_counter() - t0, len(data), fallback,
    )  # fmt: skip


def export_spec(
    spec: ArchSpec,
    out: str | os.PathLike[str],
    *,
    fmt: str = "onnx",
    weights: str | os.PathLike[str] | None = None,
    height: int | None = None,
    width: int | None = None,
    batch: int = 1,
    dynamic_batch: bool = False,
    check: bool | None = None,
    exporter: str = "auto",
    opset: int = DEFAULT_OPSET,
    seed: int = 0,
) -> ExportResult:
    """Export the network of ``spec`` to ``out`` (ONNX or TorchScript), checked, with metadata.

    Args:
        spec: the architecture.
        out: the file to write (written only once the export and the check succeeded).
        fmt: ``onnx`` or ``torchscript``.
        weights: a checkpoint (``{"state_dict": ...}``) to load; else a seeded initialisation.
        height, width: the input resolution (default: the spec's).
        batch: the batch size of the example input (the exported graph's, unless dynamic).
        dynamic_batch: export the batch dimension as dynamic.
        check: compare against PyTorch (default: where onnxruntime is installed; TorchScript is
            always checked against eager PyTorch).
        exporter: ``auto`` (dynamo, falling back to TorchScript-based), ``dynamo``,
            ``torchscript``.
        opset: ONNX opset (>= 17).
        seed: the initialisation's and the check input's seed.

    Raises:
        ArchtoolsError: bad options or checkpoint.
        ArchtoolsFailure: an export that fails (naming the part) or a failed check.
    """
    h = spec.input.height if height is None else height
    w = spec.input.width if width is None else width
    net, info = load_network(spec, weights, seed=seed)
    return export_network(
        net, spec, out, height=h, width=w, fmt=fmt, batch=batch, dynamic_batch=dynamic_batch,
        check=check, exporter=exporter, opset=opset, weights=info["weights"], seed=seed,
    )  # fmt: skip

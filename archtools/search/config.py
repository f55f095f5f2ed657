"""Configs of a search (``archtools search``) and of a discrete training run (``archtools train``).

A config is a flat mapping, read from a YAML or JSON file, overridden by command-line flags
(and ``--set KEY=VALUE``), validated, *resolved* (defaults that depend on other keys filled in:
the FLOPs budget, the gate's eps schedule, the number of steps) and saved into the run directory
as ``config.yaml``. Unknown keys and bad values are refused with an
:class:`~archtools.errors.ArchtoolsError` that names the key (and the file).

The defaults are CPU-friendly: 64 x 64 input, batch 4, a small synthetic data set, and a budget
of 40 % of the (possibly restricted) supernet's FLOPs at that size (about the paper's 10 of 24
GFLOPs at 512 x 512). The optimisation defaults are the paper's (SPEC section 9).

Example:
    >>> cfg = build_search_config({"gate": "darts"}, {"steps": 5}).resolved()
    >>> cfg.gate, cfg.steps, cfg.eps_start, round(cfg.budget_gflops, 4)
    ('softmax', 5, 1.0, 0.1638)
    >>> try:
    ...     build_search_config({"lr_arhc_start": 1.0}, source="s.yaml")
    ... except ArchtoolsError as err:
    ...     print(err)
    s.yaml: unknown config key 'lr_arhc_start' (did you mean 'lr_arch_start'?)
"""

from __future__ import annotations

import difflib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from archtools.budget.fit import FitMode
from archtools.data.heatmaps import DEFAULT_SIGMA
from archtools.data.options import RUNTIME_DATA_KEYS, DataConfig, as_block, merge_blocks
from archtools.errors import ArchtoolsError
from archtools.flops import DEFAULT_CONVENTION, GFLOP, get_convention, space_costs
from archtools.io import atomic_write_text, read_text_file
from archtools.search.schedules import DEFAULT_LAMBDA, DEFAULT_LR_ARCH, LrScheduleKind, ScheduleKind
from archtools.space.macro import MAX_SIZE, MIN_SIZE, parse_resolution
from archtools.space.searchspace import SearchSpace
from archtools.space.selection import (
    DEFAULT_PRUNE_PATIENCE,
    DEFAULT_PRUNE_THRESHOLD,
    gate_name,
    gate_rule,
)
from archtools.space.shapes import propagate

CONFIG_NAME = "config.yaml"
DEFAULT_STEPS = 30
"""Steps of a search that gives neither ``steps`` nor ``epochs``."""
DEFAULT_TRAIN_STEPS = 2400
"""Steps of a training run that gives neither ``steps`` nor ``epochs`` (the measured recipe,
``reports/train-synthetic.md``)."""
TRAIN_SIZE_HELP = (
    "synthetic scenes in the train split (null or 'stream': streamed, never repeated; "
    "archtools.data.splits)"
)
LR_SCHEDULE_HELP = (
    "the weights' learning rate over the run: constant, onecycle (torch's OneCycleLR: warm-up "
    "from lr/25, then cosine to lr/25e4) or cosine (warm-up, then cosine to 0); "
    "archtools.search.schedules.lr_at"
)
RESUMABLE_KEYS = frozenset(
    {
        "steps",
        "epochs",
        "progress",
        "checkpoint_every",
        "log_every",
        "num_threads",
        "device",
        "cudnn_benchmark",
        "matmul_precision",
        "channels_last",
    }
)
"""Keys a resumed run may change (everything else must equal the saved config)."""


class RunConfig(BaseModel):
    """What a search and a discrete training run share: data, length, optimiser, runtime."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    # input and data
    height: int = Field(64, ge=MIN_SIZE, le=MAX_SIZE, strict=True)
    width: int = Field(64, ge=MIN_SIZE, le=MAX_SIZE, strict=True)
    keypoints: int = Field(9, ge=1, strict=True)
    data: DataConfig = Field(
        default_factory=lambda: DataConfig.model_validate({}),
        description="the data block (archtools.data.options: dir, layout, object, split, "
        "subset, augment, on_error, num_workers, ...); a string: 'synthetic' or a folder",
    )
    train_size: int | None = Field(
        64,
        ge=1,
        description=TRAIN_SIZE_HELP,
    )
    val_size: int = Field(32, ge=1, description="synthetic scenes in the validation split")
    val_fraction: float = Field(0.25, gt=0, lt=1, description="folder data: share held out")
    data_seed: int = Field(0, ge=0, description="fixes the synthetic object and scenes")
    heatmap_sigma: float = Field(DEFAULT_SIGMA, gt=0)
    task_loss: Literal["kl", "mse"] = "kl"
    # length
    steps: int | None = Field(None, ge=1)
    epochs: int | None = Field(None, ge=1)
    batch_size: int = Field(4, ge=1, description="per process")
    # optimiser of the weights
    lr_weights: float = Field(1e-3, gt=0, description="the weights' (peak) learning rate")
    lr_schedule: LrScheduleKind = Field(
        "constant",
        description=LR_SCHEDULE_HELP,
    )
    lr_warmup: float = Field(
        0.3, ge=0, lt=1, description="share of the steps spent warming up (onecycle, cosine)"
    )
    weight_decay: float = Field(0.01, ge=0)
    grad_clip: float = Field(1.0, gt=0)
    # runtime
    seed: int = Field(0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: Literal["auto", "bf16", "fp16", "off"] = Field(
        "auto",
        description="autocast dtype; auto: bf16 on a CUDA device that has it, else fp16 (with "
        "loss scaling), off on the CPU (bf16 is allowed there)",
    )
    num_threads: int | None = Field(None, ge=1)
    checkpoint_every: int = Field(10, ge=1)
    keep_checkpoint: Literal["last", "weights", "none"] = Field(
        "weights",
        description="what a finished run keeps of checkpoints/last.pt: last (all of it, the "
        "optimiser state too), weights (the weights alone) or none (archtools.search.loop)",
    )
    log_every: int = Field(
        10, ge=1, description="steps between copies of the trace values off the device"
    )
    progress: bool = True
    # CUDA only (chosen, not measured: no GPU was lent): cuDNN autotuning pays off for the
    # fixed input size of a run; "high" lets float32 matmuls and convolutions use TF32;
    # channels-last is left off until measured against the fused layers' own kernels
    cudnn_benchmark: bool = Field(True, description="CUDA: torch.backends.cudnn.benchmark")
    matmul_precision: Literal["highest", "high", "medium"] = Field(
        "high", description="CUDA: torch.set_float32_matmul_precision (high: TF32)"
    )
    channels_last: bool = Field(
        False, description="model and inputs channels-last (CUDA; on the CPU in archtools train)"
    )
    convention: str = DEFAULT_CONVENTION

    @field_validator("train_size", mode="before")
    @classmethod
    def _stream(cls, v: Any) -> Any:
        return None if v == "stream" else v

    @model_validator(mode="before")
    @classmethod
    def _split_resolution(cls, data: Any) -> Any:
        if isinstance(data, dict) and "resolution" in data:
            data = dict(data)
            res = data.pop("resolution")
            if isinstance(res, str):
                data["height"], data["width"] = parse_resolution(res)
            elif isinstance(res, list | tuple) and len(res) == 2:
                data["height"], data["width"] = res
            else:
                raise ValueError("resolution must be 'HxW' or [height, width]")
        return data

    @field_validator("convention")
    @classmethod
    def _convention(cls, v: str) -> str:
        return get_convention(v).name

    @model_validator(mode="after")
    def _length(self) -> RunConfig:
        if self.steps is not None and self.epochs is not None:
            raise ValueError("give steps or epochs, not both")
        h, w = propagate(self.height, self.width).layers[-1].out_hw
        if self.batch_size * h * w < 2:  # batch norm needs 2 values per channel to train
            raise ValueError(
                f"batch_size 1 at {self.height}x{self.width} leaves 1x1 feature maps, on "
                "which batch norm cannot train: use batch_size >= 2 or a larger input"
            )
        return self

    def resolved_steps(self, steps_per_epoch: int) -> int:
        """Total steps: ``steps``, or ``epochs * steps_per_epoch``, or the default."""
        if self.steps is not None:
            return self.steps
        if self.epochs is not None:
            return self.epochs * steps_per_epoch
        return DEFAULT_STEPS

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form, in field order."""
        return self.model_dump(mode="json")


class SearchConfig(RunConfig):
    """A supernet search (SPEC section 9 defaults; see the module docstring)."""

    gate: str = "polarized"
    candidates: list[str] | list[list[str]] | None = Field(
        None, description="held candidates: one list for every layer, or 16 lists (None: all)"
    )
    fusions: list[str] | None = Field(None, description="held fusions (None: all four)")
    budget_gflops: float | None = Field(None, gt=0)
    budget_ms: float | None = Field(
        None, gt=0, description="latency budget in ms (with latency_table: the hinge and the "
        "fit are on the table's latency, archtools.search.latency)",
    )
    latency_table: str | None = Field(
        None, description="latency table (archtools latency table) at the search resolution"
    )
    budget_fraction: float = Field(
        0.4, gt=0, le=1, description="budget = this share of the supernet, when none is given"
    )
    lr_arch_start: float = Field(
        DEFAULT_LR_ARCH["budget"][0], gt=0, description="default: the FLOPs unit's"
    )
    lr_arch_end: float = Field(
        DEFAULT_LR_ARCH["budget"][1], gt=0, description="default: the FLOPs unit's"
    )
    lr_arch_schedule: ScheduleKind = "cosine"
    arch_weight_decay: float = Field(0.0, ge=0)
    eps_start: float | None = Field(None, gt=0, description="default: the gate's")
    eps_end: float | None = Field(None, gt=0, description="default: the gate's")
    eps_schedule: ScheduleKind = "exponential"
    flops_unit: Literal["gflops", "budget"] = Field(
        "budget",
        description="hinge excess in units of the budget (default: binds at every resolution) "
        "or in GFLOPs (the paper's; binds only where candidates cost ~1 GFLOPs, i.e. 512 x 512)",
    )
    lambda_start: float = Field(
        DEFAULT_LAMBDA["budget"][0], ge=0, description="default: the FLOPs unit's"
    )
    lambda_end: float = Field(
        DEFAULT_LAMBDA["budget"][1], ge=0, description="default: the FLOPs unit's"
    )
    lambda_schedule: ScheduleKind = "linear"
    tau_start: float = Field(5.0, gt=0)
    tau_end: float = Field(0.5, gt=0)
    tau_schedule: ScheduleKind = "exponential"
    alpha_init: float = 1.0
    threshold: float = Field(0.5, gt=0, lt=1, description="discretisation threshold")
    fit: FitMode = Field(
        "budget",
        description="fit the thresholded architecture to the budget (archtools.budget.fit): "
        "budget (remove by least weight per FLOP saved until it fits, then add back what still "
        "fits), fill (add back even when it already fitted, zero-cost candidates too), none",
    )
    sync_check_every: int = Field(25, ge=1, description="DDP: compare alphas across ranks")
    impl: Literal["auto", "naive", "fused"] = Field(
        "auto",
        description="supernet implementation: auto (the faster of the two, timed at the run's "
        "start at its shape, or cached: archtools.search.implprobe), naive, or fused "
        "(alias fast)",
    )
    keep_freed_memory: bool = Field(
        True,
        description="set glibc's malloc to keep freed memory for reuse (M_MMAP_MAX 0, a 1 GiB "
        "M_TRIM_THRESHOLD; process-wide, from the search's start): measured 1.05-1.13x faster "
        "fused steps at no higher peak (reports/bench-allocator.md); false leaves it as it is",
    )
    memory_limit_gb: float | None = Field(
        None,
        gt=0,
        description="memory the step may use (archtools.search.memory plans recomputation and "
        "refuses a batch that cannot fit); default: the CUDA device's memory, none on the CPU",
    )
    activations: Literal["lean", "all", "auto", "none"] = Field(
        "lean",
        description="what the fast layers keep for the backward pass: lean (hand-written "
        "backward, conv outputs only), all (recompute every chunk), auto, none",
    )
    prune: bool = Field(
        True, description="candidates closed for prune_patience steps leave the computation"
    )
    prune_threshold: float = Field(
        DEFAULT_PRUNE_THRESHOLD, ge=0, lt=1, description="a weight below this counts as closed"
    )
    prune_patience: int = Field(
        DEFAULT_PRUNE_PATIENCE, ge=1, description="consecutive closed steps before pruning"
    )
    compile: bool = Field(
        False,
        description="torch.compile the fast layers (on CPU measured slower, with minutes of "
        "compilation: reports/bench-supernet.md)",
    )

    @field_validator("gate")
    @classmethod
    def _gate(cls, v: str) -> str:
        return gate_name(v)

    @field_validator("impl", mode="before")
    @classmethod
    def _impl(cls, v: object) -> object:
        return "fused" if v == "fast" else v  # the older name (archtools.nn.backend.ALIASES)

    @model_validator(mode="before")
    @classmethod
    def _lambda_of_unit(cls, data: Any) -> Any:
        """Lambda's and the architecture lr's defaults follow the FLOPs unit."""
        if isinstance(data, dict) and data.get("flops_unit") in DEFAULT_LAMBDA:
            start, end = DEFAULT_LAMBDA[data["flops_unit"]]
            lr_start, lr_end = DEFAULT_LR_ARCH[data["flops_unit"]]
            data = {"lambda_start": start, "lambda_end": end,
                    "lr_arch_start": lr_start, "lr_arch_end": lr_end, **data}  # fmt: skip
        return data

    def space(self) -> SearchSpace:
        """The (restricted) search space held by the supernet."""
        return SearchSpace.restricted(self.candidates, self.fusions)

    def resolved(self) -> SearchConfig:
        """A copy with the gate's eps defaults, the budget and the canonical names filled in."""
        start, end = gate_rule(self.gate).default_eps
        space = self.space()
        budget = self.budget_gflops
        if budget is None:
            costs = space_costs(self.height, self.width, self.keypoints, self.convention)
            held = sum(
                int(costs.candidate_flops[i, j])
                for i, m in enumerate(space.allowed)
                for j in range(costs.candidate_flops.shape[1])
                if m >> j & 1
            )
            fused = sum(int(costs.fusion_flops[f]) for f in space.fusions)
            budget = round(self.budget_fraction * (held + fused + costs.fixed_flops) / GFLOP, 6)
        return self.model_copy(
            update={
                "eps_start": start if self.eps_start is None else self.eps_start,
                "eps_end": end if self.eps_end is None else self.eps_end,
                "budget_gflops": budget,
            }
        )


class TrainConfig(RunConfig):
    """Training a discrete network from a spec; ``height``/``width``/``keypoints`` default to it.

    The defaults are the measured recipe (``reports/train-synthetic.md``): synthetic scenes
    streamed (never repeated), batch 16, AdamW with the one-cycle schedule to 4e-3, the KL
    heatmap loss, 2400 steps, the fusion's projections balanced on the first batch (README:
    the recipe); 200 validation scenes scored (keypoint error in pixels, ADD(-S)) at every
    checkpoint, the best kept.
    """

    train_size: int | None = Field(
        None,
        ge=1,
        description=TRAIN_SIZE_HELP,
    )
    val_size: int = Field(200, ge=1, description="synthetic scenes in the validation split")
    batch_size: int = Field(16, ge=1, description="per process")
    lr_weights: float = Field(4e-3, gt=0, description="the weights' (peak) learning rate")
    lr_schedule: LrScheduleKind = Field(
        "onecycle",
        description=LR_SCHEDULE_HELP,
    )
    checkpoint_every: int = Field(200, ge=1)
    compile: bool = Field(
        False,
        description="train through torch.compile (inductor); not the default: see "
        "reports/train-synthetic.md for what it measured on a CPU",
    )
    fusion_init: Literal["balanced", "default"] = Field(
        "balanced",
        description="balanced: before the first step, scale the fusion's four projections to "
        "unit output std on the first batch (archtools.nn.network.balance_fusion_inputs); "
        "default: PyTorch's initialisation as it is",
    )
    select: Literal["best", "last"] = Field(
        "best",
        description="which weights model.pt keeps: best (lowest validation keypoint error of "
        "the checkpoints) or last",
    )

    def resolved_steps(self, steps_per_epoch: int) -> int:
        """Total steps: ``steps``, or ``epochs * steps_per_epoch``, or the recipe's default."""
        if self.steps is None and self.epochs is None:
            return DEFAULT_TRAIN_STEPS
        return super().resolved_steps(steps_per_epoch)


def _first_error(exc: ValidationError, source: str | None) -> ArchtoolsError:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    msg = str(err["msg"]).removeprefix("Value error, ")
    got = err.get("input")
    shown = "" if isinstance(got, dict) else f" (got {got!r})"
    where_key = f"config key {loc!r}: " if loc else "config: "
    return ArchtoolsError(f"{where_key}{msg}{shown}", where=source)


def _check_keys(data: Mapping[str, Any], model: type[RunConfig], source: str | None) -> None:
    allowed = [*model.model_fields, "resolution"]
    for key in data:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ArchtoolsError(f"unknown config key {key!r}{hint}", where=source)


def _build(
    model: type[RunConfig],
    base: Mapping[str, Any] | None,
    overrides: Mapping[str, Any] | None,
    source: str | None,
) -> Any:
    data = dict(base or {})
    _check_keys(data, model, source)
    over = {k: v for k, v in (overrides or {}).items() if v is not None}
    _check_keys(over, model, "command line")
    if "steps" in over:
        data.pop("epochs", None)
    if "epochs" in over:
        data.pop("steps", None)
    if "resolution" in over:
        data.pop("height", None)
        data.pop("width", None)
    if isinstance(over.get("data"), dict) and isinstance(as_block(data.get("data")), dict):
        over = {**over, "data": merge_blocks(as_block(data["data"]), over["data"])}  # per key
    data.update(over)
    try:
        cfg = model(**data)
    except ValidationError as exc:
        raise _first_error(exc, source) from None
    if isinstance(cfg, SearchConfig):
        _check_space(cfg, source)
    return cfg


def _check_space(cfg: SearchConfig, source: str | None) -> None:
    try:
        cfg.space()
    except ArchtoolsError as exc:
        key = "fusions" if "fusion" in exc.message else "candidates"
        raise ArchtoolsError(f"config key {key!r}: {exc}", where=source) from None


def build_search_config(
    base: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    source: str | None = None,
) -> SearchConfig:
    """Validate a search config: ``base`` (e.g. a file's mapping) updated by ``overrides``.

    ``None`` values in ``overrides`` mean "not given". Giving ``steps`` drops the base's
    ``epochs`` and vice versa; ``resolution`` ("HxW") replaces ``height`` and ``width``.

    Raises:
        ArchtoolsError: an unknown key or a bad value, the key named.
    """
    return _build(SearchConfig, base, overrides, source)


def build_train_config(
    base: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    source: str | None = None,
) -> TrainConfig:
    """Validate a training config (same rules as :func:`build_search_config`)."""
    return _build(TrainConfig, base, overrides, source)


def load_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML (``.yaml``/``.yml``) or JSON config file into a mapping.

    Raises:
        ArchtoolsError: missing or unreadable file, a parse error (with its line), not a mapping.
    """
    p = Path(path)
    try:
        text = read_text_file(p, "config")
    except (OSError, UnicodeDecodeError) as exc:
        raise ArchtoolsError(f"cannot read config: {exc}", where=str(p)) from None
    try:
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except json.JSONDecodeError as exc:
        raise ArchtoolsError(
            f"bad JSON: {exc.msg}", where=f"{p}:{exc.lineno}:{exc.colno}"
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{p}:{mark.line + 1}" if mark is not None else str(p)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ArchtoolsError(f"bad YAML: {problem}", where=where) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ArchtoolsError("a config must be a mapping of keys to values", where=str(p))
    return data


def parse_set_options(items: list[str] | None) -> dict[str, Any]:
    """``["key=value", ...]`` (values parsed as YAML scalars/lists) into a mapping.

    Example:
        >>> parse_set_options(["lr_arch_start=0.05", "fusions=[simple, se]", "progress=false"])
        {'lr_arch_start': 0.05, 'fusions': ['simple', 'se'], 'progress': False}
    """
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ArchtoolsError(f"expected KEY=VALUE, got {item!r}", where="--set")
        try:
            parsed = yaml.safe_load(value)
        except yaml.YAMLError:
            raise ArchtoolsError(
                f"cannot parse the value of {key.strip()!r}", where="--set"
            ) from None
        *outer, last = key.strip().split(".")  # data.augment.rotate=0: a key of a block
        nested: dict[str, Any] = {last: parsed}
        for part in reversed(outer):
            nested = {part: nested}
        out = merge_blocks(out, nested)
    return out


def save_config(cfg: RunConfig, path: str | os.PathLike[str]) -> None:
    """Write the config as YAML (keys in field order) atomically."""
    atomic_write_text(path, yaml.safe_dump(cfg.to_dict(), sort_keys=False))


def check_resume_config(saved: RunConfig, given: RunConfig) -> None:
    """Refuse a resume whose config differs from the saved one beyond :data:`RESUMABLE_KEYS`.

    Raises:
        ArchtoolsError: naming the first key that differs.
    """
    a, b = saved.to_dict(), given.to_dict()
    for d in (a, b):  # the data block's worker and cache keys change speed, not the batches
        d["data"] = {k: v for k, v in d["data"].items() if k not in RUNTIME_DATA_KEYS}
    for key in a:
        if key not in RESUMABLE_KEYS and a[key] != b[key]:
            raise ArchtoolsError(
                f"config key {key!r} differs from the run being resumed "
                f"({a[key]!r} saved, {b[key]!r} given)",
                where="--resume",
            )

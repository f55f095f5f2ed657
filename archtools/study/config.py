"""The config of a study (``archtools study CONFIG``): gates x budgets x seeds, and the settings.

A YAML or JSON mapping:

.. code-block:: yaml

    name: study-synthetic
    gates: [polarized, softmax, sigmoid, random]   # random: drawn uniformly under the budget
    budgets_gflops: [0.03]        # or budget_fractions: [0.4] (share of the held supernet)
    seeds: [0, 1, 2]
    common: {resolution: 64x64, batch_size: 2, train_size: 48, val_size: 24}
    search: {candidates: [k3_e1_g3, k3_e3_g5, k5_e6_g3, skip], steps: 120}
    train: {steps: 200}
    eval: {n: 64}                 # synthetic test scenes after the train and validation ones
    jobs: 1
    cluster: {partition: gpu, time_limit: "12:00:00", gpus_per_run: 1}  # --backend slurm

``common`` goes into both the search and the training config (data, resolution, batch,
threads); ``search`` and ``train`` are checked by the search and training config builders
(:mod:`archtools.search.config`), so every key they take is allowed and a wrong one is named.
The study sets ``gate``, ``seed``, ``budget_gflops`` (or ``budget_fraction``) of each search and
the ``seed`` of each training run, and turns progress bars off.

Example:
    >>> cfg = StudyConfig.model_validate({"gates": ["darts"], "seeds": [0, 1]})
    >>> cfg.gates, [r.run_id for r in cfg.plan()]
    (['softmax'], ['softmax-default-s0', 'softmax-default-s1'])
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from archtools.errors import ArchtoolsError
from archtools.search.config import build_search_config, build_train_config, load_config_file
from archtools.space.selection import gate_name
from archtools.study.cluster import ClusterSettings


class EvalSettings(BaseModel):
    """How each trained network is scored."""

    model_config = ConfigDict(extra="forbid")

    n: int | None = Field(
        64,
        ge=1,
        description="test samples: synthetic scenes after train + validation, or the "
        "first n of `data` (None: all of `data`)",
    )
    data: str | None = Field(None, description="a data directory instead of synthetic scenes")
    layout: str = Field("synthetic", description="layout of `data`: synthetic, bop, speedplus")
    split: str | None = None
    threshold: float = Field(0.1, gt=0, description="ADD(-S) threshold x diameter")
    batch_size: int = Field(8, ge=1)


@dataclass(frozen=True)
class RunPlan:
    """One run of a study: a gate, a budget, a seed.

    Attributes:
        gate: canonical gate name.
        budget_gflops: the budget in GFLOPs (None: ``budget_fraction`` sets it).
        budget_fraction: share of the held supernet (None: ``budget_gflops`` is given).
        seed: the seed of search and training.
    """

    gate: str
    budget_gflops: float | None
    budget_fraction: float | None
    seed: int

    @property
    def budget_label(self) -> str:
        """``b<GFLOPs>``, ``f<fraction>`` or ``default``."""
        if self.budget_gflops is not None:
            return f"b{self.budget_gflops:g}"
        return f"f{self.budget_fraction:g}" if self.budget_fraction is not None else "default"

    @property
    def run_id(self) -> str:
        """The run's directory name: ``<gate>-<budget>-s<seed>``."""
        return f"{self.gate}-{self.budget_label}-s{self.seed}"


class StudyConfig(BaseModel):
    """A study: see the module docstring."""

    model_config = ConfigDict(extra="forbid")

    name: str = "study"
    gates: list[str] = Field(default_factory=lambda: ["polarized", "softmax", "sigmoid"])
    budgets_gflops: list[float] | None = None
    budget_fractions: list[float] | None = None
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2])
    common: dict[str, Any] = Field(default_factory=dict)
    search: dict[str, Any] = Field(default_factory=dict)
    train: dict[str, Any] = Field(default_factory=dict)
    eval: EvalSettings = Field(default_factory=lambda: EvalSettings.model_validate({}))
    jobs: int = Field(1, ge=1, description="runs at once (overridden by --jobs)")
    cluster: ClusterSettings | None = Field(
        None, description="SLURM resources per run (archtools.study.cluster; --backend slurm)"
    )

    @field_validator("gates")
    @classmethod
    def _gates(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("give at least one gate")
        return [g if g == "random" else gate_name(g) for g in v]

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v: list[int]) -> list[int]:
        if not v or any(s < 0 for s in v) or len(set(v)) != len(v):
            raise ValueError("seeds must be distinct integers >= 0, at least one")
        return v

    @model_validator(mode="after")
    def _budgets(self) -> StudyConfig:
        if self.budgets_gflops is not None and self.budget_fractions is not None:
            raise ValueError("give budgets_gflops or budget_fractions, not both")
        for b in (self.budgets_gflops or []) + (self.budget_fractions or []):
            if b <= 0:
                raise ValueError(f"budgets must be > 0, got {b}")
        return self

    def plan(self) -> list[RunPlan]:
        """Every run, gate-major, then budget, then seed."""
        if self.budgets_gflops:
            budgets: list[tuple[float | None, float | None]] = [
                (b, None) for b in self.budgets_gflops
            ]
        elif self.budget_fractions:
            budgets = [(None, f) for f in self.budget_fractions]
        else:
            budgets = [(None, None)]
        return [RunPlan(g, b, f, s) for g in self.gates for b, f in budgets for s in self.seeds]

    def search_settings(self, run: RunPlan) -> dict[str, Any]:
        """The search config mapping of a run."""
        out: dict[str, Any] = {**self.common, **self.search, "seed": run.seed}
        if run.gate != "random":  # the random arm searches nothing: its space and budget only
            out["gate"] = run.gate
        out["progress"] = False
        if run.budget_gflops is not None:
            out["budget_gflops"] = run.budget_gflops
        if run.budget_fraction is not None:
            out["budget_fraction"] = run.budget_fraction
        return out

    def train_settings(self, run: RunPlan) -> dict[str, Any]:
        """The training config mapping of a run."""
        return {**self.common, **self.train, "seed": run.seed, "progress": False}

    def check(self, source: str | None = None) -> None:
        """Build every run's search and training config once (a bad key is named)."""
        for run in self.plan():
            build_search_config(self.search_settings(run), source=source)
            build_train_config(self.train_settings(run), source=source)


def load_study_config(path: str | os.PathLike[str]) -> StudyConfig:
    """Read and check a study config file.

    Raises:
        ArchtoolsError: unreadable file, an unknown key, a bad value (the key and file named).
    """
    p = Path(path)
    data = load_config_file(p)
    try:
        cfg = StudyConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        raise ArchtoolsError(f"study key {loc!r}: {msg}", where=str(p)) from None
    cfg.check(str(p))
    return cfg

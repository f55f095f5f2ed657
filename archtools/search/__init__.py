"""The supernet search: gates, schedules, objective, trainer, trace, checkpoints, discretisation.

Names are loaded on first use (PEP 562), so that ``archtools.nn.supernet`` can import the gate
functions without pulling in the trainer.

Example:
    >>> from archtools.search import Schedule
    >>> Schedule(0.1, 1.0).at(2, 2)
    1.0
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Schedule": "schedules",
    "SearchSchedules": "schedules",
    "FlopsTerm": "objective",
    "heatmap_loss": "objective",
    "flops_penalty": "objective",
    "SearchConfig": "config",
    "TrainConfig": "config",
    "build_search_config": "config",
    "build_train_config": "config",
    "load_config_file": "config",
    "TraceWriter": "trace",
    "truncate_csv": "trace",
    "save_checkpoint": "checkpoint",
    "load_checkpoint": "checkpoint",
    "discretize": "discretize",
    "supernet_spec": "discretize",
    "Search": "trainer",
    "SearchResult": "trainer",
    "run_search": "trainer",
    "TrainResult": "train",
    "train_network": "train",
    "run_demo_search": "demo",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'archtools.search' has no attribute {name!r}")
    return getattr(importlib.import_module(f"archtools.search.{_EXPORTS[name]}"), name)


def __dir__() -> list[str]:
    return __all__

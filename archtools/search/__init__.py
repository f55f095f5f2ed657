"""The supernet search: schedules, objective, config, trainer, trace, checkpoints, discretisation.

Names are loaded on first use (PEP 562): the package holds torch-free modules
(:mod:`~archtools.search.config`, :mod:`~archtools.search.schedules`) beside the torch ones, and
importing ``archtools.search.config`` runs this file first, so plain imports here would make
parsing a config (the CLI checks it before any torch work) import torch and the trainer.
The discretisation function is not among these names: its module has the same name, and a
package attribute ``discretize`` is that module once anything has imported it; use
``from archtools.search.discretize import discretize``.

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
    "supernet_spec": "discretize",
    "Search": "trainer",
    "SearchResult": "trainer",
    "run_search": "trainer",
    "TrainResult": "train",
    "train_network": "train",
    "run_demo_search": "demo",
    "run_demo": "demo",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'archtools.search' has no attribute {name!r}")
    return getattr(importlib.import_module(f"archtools.search.{_EXPORTS[name]}"), name)


def __dir__() -> list[str]:
    return __all__

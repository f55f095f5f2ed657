"""A latency budget for the search (``budget_ms`` + ``latency_table`` in the config).

The budget itself, its hinge term and its fit against the table are torch-free and live in
:mod:`archtools.budget.latency`, so that ``archtools discretize RUN`` (the analysis layer) makes
the trainer's decision with the same code; this module keeps the search's import path.

Example:
    >>> from archtools.search.config import build_search_config
    >>> LatencyBudget.from_config(build_search_config({"resolution": "32x32"})) is None
    True
"""

from __future__ import annotations

from archtools.budget.latency import LatencyBudget

__all__ = ["LatencyBudget"]

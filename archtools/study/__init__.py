"""Studies: the paper's comparison of gates at equal budget as one command (``archtools study``).

Gates x budgets x seeds, each searched, discretised to the budget, retrained and evaluated
(:mod:`~archtools.study.runner`), summarised as a table like the paper's Table 3 with figures
(:mod:`~archtools.study.report`); configured by a YAML file (:mod:`~archtools.study.config`).
"""

from __future__ import annotations

from archtools.study.config import RunPlan, StudyConfig, load_study_config
from archtools.study.report import summary_table, write_report
from archtools.study.runner import run_one, run_study

__all__ = [
    "RunPlan",
    "StudyConfig",
    "load_study_config",
    "run_one",
    "run_study",
    "summary_table",
    "write_report",
]

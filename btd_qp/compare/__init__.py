"""Solver comparison for BTD: every method on seeded problem families, closed form as truth.

The reference tool to choose a solver for Bézier trajectory deformation, in the spirit of
qpbenchmark for this problem family::

    from btd_qp.compare import run_comparison, write_report

    result = run_comparison(families=["square", "linear"], sizes=[16, 256], repeats=3)
    write_report(result, "compare-results")     # CSV, markdown summary, plots

or ``btd-qp compare`` on the command line (:mod:`btd_qp.compare.cli`). Problem generators
are in :mod:`~btd_qp.compare.families`, the measurement loop in :mod:`~btd_qp.compare.sweep`,
the outputs in :mod:`~btd_qp.compare.report`.
"""

from __future__ import annotations

from .families import FAMILIES, ProblemSpec, make_problem, resolve_families
from .report import COLUMNS, markdown_summary, summarise, write_report
from .sweep import (
    DEFAULT_SIZES,
    WARM_MEANING,
    ComparisonResult,
    MethodSpec,
    comparison_methods,
    resolve_methods,
    run_comparison,
)

__all__ = [
    "COLUMNS",
    "DEFAULT_SIZES",
    "FAMILIES",
    "WARM_MEANING",
    "ComparisonResult",
    "MethodSpec",
    "ProblemSpec",
    "comparison_methods",
    "make_problem",
    "markdown_summary",
    "resolve_families",
    "resolve_methods",
    "run_comparison",
    "summarise",
    "write_report",
]

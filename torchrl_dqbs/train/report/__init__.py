"""Turn trainer run directories (Hydra runs / multirun sweeps) into figures and tables.

Usage::

    python -m torchrl_dqbs.train.report SWEEP_DIR [MORE_DIRS ...] [--out DIR] [--algo NAME]
        [--group-by KEY ...] [--reps N] [--best ENV=VALUE ...]

Loading and grouping runs: :mod:`.runs`; every estimator and interval: :mod:`.stats`; the
tables as DataFrames: :mod:`.tables`, written with ``DataFrame.to_markdown`` by :mod:`.markdown`;
the figures (seaborn, rliable): :mod:`.figures`; what each output holds: docs/training.md, "The
report". Application module: imports numpy, omegaconf, pyyaml and the ``report`` extra, not torch.
"""

from .catalog import CatalogError
from .cli import main, write_report
from .figures import plot_comparison, plot_performance_profile
from .markdown import Comparison, Reference, summary_markdown, versus_comparison
from .runs import ABLATION_KEYS, CELL_KEYS, ReportError, load_runs, run_table, swept_keys
from .stats import bootstrap_ci, difference_test
from .tables import (
    aggregate,
    aggregate_improvement,
    cell_statistics,
    improvement,
    normalization,
    settings_versus,
    summarize,
    versus,
    versus_all,
    with_holm,
)

__all__ = [
    "ABLATION_KEYS", "CELL_KEYS", "CatalogError", "Comparison", "Reference", "ReportError",
    "aggregate", "aggregate_improvement", "bootstrap_ci", "cell_statistics",
    "difference_test", "improvement", "load_runs", "main", "normalization", "plot_comparison",
    "plot_performance_profile", "run_table", "settings_versus", "summarize", "summary_markdown",
    "swept_keys", "versus", "versus_all", "versus_comparison", "with_holm", "write_report",
]  # fmt: skip

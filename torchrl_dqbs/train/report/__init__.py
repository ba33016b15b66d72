"""Turn trainer run directories (Hydra runs / multirun sweeps) into figures and tables.

Usage::

    python -m torchrl_dqbs.train.report SWEEP_DIR [MORE_DIRS ...] [--out DIR] [--algo NAME]
        [--group-by KEY ...] [--reps N] [--best ENV=VALUE ...]

A *run directory* holds ``.hydra/config.yaml`` (a Hydra run, a multirun job, or a ``seed=<s>/``
lane of a lanes job) and the trainer's ``eval.csv``. A run is *complete* iff its last evaluation
is at the configured ``episodes`` or later, or has spent its frame budget ``frames``; other runs
are listed with the reason (and their ``FAILED`` file's first line) and enter no statistic.
Runs group by env x buffer x algo and every ablation key (:data:`ABLATION_KEYS`) that varies
inside a cell, or ``--group-by``'s keys; seeds are the replicates.

Outputs (in ``--out``, default ``<first dir>/report``): ``summary.md`` / ``summary.csv`` (per
group final and AUC, the mean of ``return_smoothed`` over the evaluations, with 95% bootstrap
CIs; ``--algo`` against each other algorithm with the difference's CI, p-value and verdict
before and after Holm-Bonferroni, ``versus.csv``; mean and IQM, ``cell_stats.csv``; the
probability of improvement, ``improvement.csv``; the incomplete runs), ``runs.csv``,
``aggregate.md`` with ``aggregate.csv``, ``aggregate_improvement.csv`` and
``normalization.csv`` (across envs, on scores normalized between a random policy's return and
the best reachable one), and the figures ``comparison.png`` (learning curves per env x
buffer), ``ablation_<env>_<buffer>.png`` (one line per swept setting) and
``performance_profile.png``. The statistics are :mod:`.stats`'s (scipy's bootstrap and
rliable's, Agarwal et al. 2021); the tables are :mod:`.tables`' DataFrames, written by
:mod:`.markdown` with ``DataFrame.to_markdown``; the figures are seaborn's and rliable's.

Application module: imports numpy, omegaconf, pyyaml and the ``report`` extra, not torch.
"""

from .catalog import CatalogError
from .cli import main, write_report
from .figures import plot_comparison, plot_performance_profile
from .markdown import Comparison, Reference, Summary, summary_markdown, versus_comparison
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
    "Summary", "aggregate", "aggregate_improvement", "bootstrap_ci", "cell_statistics",
    "difference_test", "improvement", "load_runs", "main", "normalization", "plot_comparison",
    "plot_performance_profile", "run_table", "settings_versus", "summarize", "summary_markdown",
    "swept_keys", "versus", "versus_all", "versus_comparison", "with_holm", "write_report",
]  # fmt: skip

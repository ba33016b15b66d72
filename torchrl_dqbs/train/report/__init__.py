"""Turn trainer run directories (Hydra runs / multirun sweeps) into figures and tables.

Usage::

    python -m torchrl_dqbs.train.report SWEEP_DIR [MORE_DIRS ...] [--out DIR] [--group-by KEY ...]
        [--reps N] [--best ENV=VALUE ...]

A *run directory* is any directory holding ``.hydra/config.yaml`` (a Hydra single run,
or one job dir ``<sweep_dir>/<job_num>/`` of a multirun; a job of ``seed=[...]`` lanes is not
a run, its lanes' ``seed=<s>/`` directories are, unless it failed). The trainer writes ``eval.csv``
(``episode,frames,return,return_smoothed,wall_s``, one row per evaluation) next to it.
A run is *complete* iff its ``eval.csv`` has a last evaluation at ``episode >= episodes``
(the configured training length) or, with a frame budget (``frames``), at ``frames`` or more;
anything else is listed as incomplete / failed, with
the first line of its ``FAILED`` file where one exists, and never enters the statistics.

Runs are grouped by env x buffer x algo plus every ablation key
(:data:`ABLATION_KEYS`) whose value varies inside at least one env x buffer x algo cell,
i.e. what the sweep swept; seeds are the replicates. ``--group-by`` replaces the detected
keys (env, buffer and algo are always kept; ``--group-by`` with no key groups by those
three only).

Outputs (in ``--out``, default ``<first dir>/report``):

- ``comparison.png``: the paper's Figure 2 form, one panel per env x buffer, mean of
  ``return_smoothed`` over seeds with a +-1 std band (population std, ``ddof=0``, as
  ``numpy.std``), one line per group;
- ``ablation_<env>_<buffer>.png``: when a key was swept, one figure per env x buffer with
  one line per value of the swept key(s);
- ``summary.csv`` / ``summary.md``: one row per group with n seeds, final smoothed return
  and normalized area under the smoothed curve (mean over evaluations of
  ``return_smoothed``), each as mean and 95% percentile-bootstrap CI over seeds
  (``scipy.stats.bootstrap``, fixed seed; missing for n = 1), and the paper's Figure-2
  value for the cell (read off its plots, approximate); ``summary.md`` then compares
  DQBS with DQN and the ablations per env x buffer and lists the incomplete / failed runs;
- ``versus.csv``: DQBS against DQN, BackwardDQN and MultiBatchDQN, each where the sweep has
  it, per env x buffer (final and AUC): both means, the difference with its 95% bootstrap CI,
  the probability of improvement and the verdict: ``better`` / ``worse`` where the CI of the
  difference excludes 0, else ``not separated`` (written when no key is swept); then the
  p-value from the same bootstrap and the verdict after Holm-Bonferroni correction over all
  of the report's comparisons (``p_value``, ``p_holm``, ``verdict_holm``;
  :func:`with_holm`); ``python -m torchrl_dqbs.train.report.verdicts`` corrects families
  that span several reports (:mod:`.verdicts`);
- ``runs.csv``: one row per discovered run (status, reason, final, AUC);
- the statistics of Agarwal et al., "Deep RL at the Edge of the Statistical Precipice"
  (NeurIPS 2021), through rliable (:mod:`torchrl_dqbs.train.report.stats`; ``--reps`` bootstrap
  resamples, default 2000, seeded):

  - ``cell_stats.csv`` and a ``summary.md`` section: per group and metric (final, AUC) the
    mean and the IQM (interquartile mean) over seeds with 95% percentile bootstrap CIs;
  - ``improvement.csv`` and a ``summary.md`` section: per env x buffer the probability of
    improvement P(DQBS > Y) + 0.5 P(tie) over seed pairs, Y each other algorithm and each
    other swept setting, with its 95% bootstrap CI;
  - ``aggregate.md``, ``aggregate.csv``, ``aggregate_improvement.csv``,
    ``normalization.csv``: across envs, on scores normalized between a uniformly random
    policy's measured return (0) and the best reachable return (1; exact for CartPole,
    the best final return in the data for Acrobot and MountainCar unless ``--best``):
    mean, IQM and optimality gap with 95% stratified bootstrap CIs (seeds resampled within
    each env), and the probability of improvement averaged over envs;
  - ``performance_profile.png``: the fraction of runs whose normalized score exceeds tau,
    per buffer and metric, with 95% stratified bootstrap bands.

Notebook use: :func:`load_runs`, :func:`summarize`, :func:`versus`, :func:`plot_comparison`,
:func:`plot_ablation`, :func:`incomplete_runs`, :func:`difference_test`,
:func:`with_holm`, :func:`settings_versus`, :func:`run_table`, :func:`cell_statistics`,
:func:`improvement`, :func:`normalization`, :func:`normalized_runs`, :func:`aggregate`,
:func:`aggregate_improvement`, :func:`plot_performance_profile`, :func:`write_report`,
:func:`main`, all importable from here.

The modules: ``runs`` (discovery, loading, the run table, the cells and their order),
``tables`` (the statistics), ``figures``, ``markdown`` (``summary.md``, ``aggregate.md``)
and ``cli`` (:func:`write_report`, the command line).

Application module: imports numpy, omegaconf and pyyaml (run configs) and the ``report`` extra
(pandas, scipy, matplotlib, rliable), not torch.
"""

from .cli import main, write_report
from .figures import plot_ablation, plot_comparison, plot_performance_profile
from .runs import (
    ABLATION_KEYS,
    CELL_KEYS,
    EVAL_COLUMNS,
    PAPER_FIGURE2_FINAL,
    RUN_COLUMNS,
    ReportError,
    discover_runs,
    incomplete_runs,
    load_run,
    load_runs,
    run_table,
    swept_keys,
)
from .tables import (
    aggregate,
    aggregate_improvement,
    bootstrap_ci,
    cell_statistics,
    difference_ci,
    difference_test,
    improvement,
    normalization,
    normalized_runs,
    settings_versus,
    summarize,
    verdict,
    versus,
    with_holm,
)

__all__ = [
    "ABLATION_KEYS",
    "CELL_KEYS",
    "EVAL_COLUMNS",
    "PAPER_FIGURE2_FINAL",
    "RUN_COLUMNS",
    "ReportError",
    "aggregate",
    "aggregate_improvement",
    "bootstrap_ci",
    "cell_statistics",
    "difference_ci",
    "difference_test",
    "discover_runs",
    "improvement",
    "incomplete_runs",
    "load_run",
    "load_runs",
    "main",
    "normalization",
    "normalized_runs",
    "plot_ablation",
    "plot_comparison",
    "plot_performance_profile",
    "run_table",
    "settings_versus",
    "summarize",
    "swept_keys",
    "verdict",
    "versus",
    "with_holm",
    "write_report",
]

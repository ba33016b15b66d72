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
  difference excludes 0, else ``not separated`` (written when no key is swept);
- ``runs.csv``: one row per discovered run (status, reason, final, AUC);
- the statistics of Agarwal et al., "Deep RL at the Edge of the Statistical Precipice"
  (NeurIPS 2021), through rliable (:mod:`torchrl_dqbs.train.stats`; ``--reps`` bootstrap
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
:func:`plot_ablation`, :func:`incomplete_runs`, :func:`run_table`, :func:`cell_statistics`,
:func:`improvement`, :func:`normalization`, :func:`normalized_runs`, :func:`aggregate`,
:func:`aggregate_improvement`, :func:`plot_performance_profile`, :func:`main`.
The plotting functions build :class:`matplotlib.figure.Figure` objects directly (no
pyplot, no global backend switch; PNGs are rendered by Agg).

Application module: imports numpy, omegaconf and pyyaml (run configs) and the ``report`` extra
(pandas, scipy, matplotlib, rliable), not torch.
"""

from __future__ import annotations

import argparse
import collections
import inspect
import math
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

__all__ = [
    "ABLATION_KEYS",
    "PAPER_FIGURE2_FINAL",
    "aggregate",
    "aggregate_improvement",
    "bootstrap_ci",
    "cell_statistics",
    "difference_ci",
    "discover_runs",
    "improvement",
    "incomplete_runs",
    "load_runs",
    "main",
    "normalization",
    "normalized_runs",
    "plot_ablation",
    "plot_comparison",
    "plot_performance_profile",
    "run_table",
    "summarize",
    "swept_keys",
    "verdict",
    "versus",
]

#: Config keys (dotted) of the ablations; a sweep "swept" those that vary in a cell.
#: ``episodes`` is included so that runs of different lengths are never averaged together.
ABLATION_KEYS: tuple[str, ...] = (
    "backward_steps",
    "buffer.size",
    "buffer.alpha",
    "buffer.beta",
    "lr",
    "episodes",
    "frame_budget",
)
CELL_KEYS: tuple[str, ...] = ("env", "buffer", "algo")
EVAL_COLUMNS: tuple[str, ...] = ("episode", "frames", "return", "return_smoothed", "wall_s")
RUN_COLUMNS: tuple[str, ...] = (
    "run_dir",
    "status",
    "reason",
    "env",
    "buffer",
    "algo",
    "seed",
    "episodes",
    "frame_budget",
    "eval_gamma",
    "backward_steps",
    "buffer.size",
    "buffer.alpha",
    "buffer.beta",
    "lr",
    "overrides",
)
_CONFIG_PATHS = {  # column -> dotted config key
    "env": "env.name",
    "buffer": "buffer.name",
    "algo": "algo.name",
    "seed": "seed",
    "episodes": "episodes",
    "frame_budget": "frames",  # the config's frame budget (null: none); "frames" is eval.csv's
    "eval_gamma": "eval.gamma",  # the discount of the evaluation returns
    "backward_steps": "backward_steps",
    "buffer.size": "buffer.size",
    "buffer.alpha": "buffer.alpha",
    "buffer.beta": "buffer.beta",
    "lr": "lr",
}

ENV_LABELS = {
    "cartpole": "CartPole-v0",
    "acrobot": "Acrobot-v1",
    "mountaincar": "MountainCar-v0",
    "cartpole_v1": "CartPole-v1",
    "lunarlander": "LunarLander-v3",
}
ALGO_LABELS = {
    "dqn": "DQN",
    "backward_dqn": "BackwardDQN",
    "multibatch_dqn": "MultiBatchDQN",
    "dqbs": "DQBS",
}
_ENV_ORDER = list(ENV_LABELS)
_BUFFER_ORDER = ["random", "prioritized", "paper_prioritized"]
_ALGO_ORDER = ["dqn", "backward_dqn", "multibatch_dqn", "dqbs"]
_ALGO_COLORS = {
    "dqn": "tab:blue",
    "backward_dqn": "tab:orange",
    "multibatch_dqn": "tab:green",
    "dqbs": "tab:red",
}

#: The paper's Figure 2 at the last episode, read by eye off its plots (APPROXIMATE:
#: +-5 on CartPole, +-15 elsewhere), transcribed from the values read off the paper's plots.
#: Keys: (env, buffer, algo) as in the trainer's config names. Mean over 4 seeds of the
#: smoothed greedy return (gamma 0.999) at the paper's own settings.
PAPER_FIGURE2_FINAL: dict[tuple[str, str, str], float] = {
    ("cartpole", "random", "dqn"): 165.0,
    ("cartpole", "random", "backward_dqn"): 160.0,
    ("cartpole", "random", "multibatch_dqn"): 155.0,
    ("cartpole", "random", "dqbs"): 180.0,
    ("acrobot", "random", "dqn"): -140.0,
    ("acrobot", "random", "backward_dqn"): -210.0,
    ("acrobot", "random", "multibatch_dqn"): -200.0,
    ("acrobot", "random", "dqbs"): -225.0,
    ("mountaincar", "random", "dqn"): -145.0,
    ("mountaincar", "random", "backward_dqn"): -150.0,
    ("mountaincar", "random", "multibatch_dqn"): -145.0,
    ("mountaincar", "random", "dqbs"): -120.0,
    ("cartpole", "prioritized", "dqn"): 168.0,
    ("cartpole", "prioritized", "backward_dqn"): 110.0,
    ("cartpole", "prioritized", "multibatch_dqn"): 153.0,
    ("cartpole", "prioritized", "dqbs"): 178.0,
    ("acrobot", "prioritized", "dqn"): -290.0,
    ("acrobot", "prioritized", "backward_dqn"): -350.0,
    ("acrobot", "prioritized", "multibatch_dqn"): -350.0,
    ("acrobot", "prioritized", "dqbs"): -220.0,
    ("mountaincar", "prioritized", "dqn"): -181.0,
    ("mountaincar", "prioritized", "backward_dqn"): -181.0,
    ("mountaincar", "prioritized", "multibatch_dqn"): -181.0,
    ("mountaincar", "prioritized", "dqbs"): -167.0,
}


#: The paper's training length per env: its Figure-2 value is shown only for groups
#: whose runs were configured to train exactly that long.
PAPER_EPISODES: dict[str, int] = {"cartpole": 200, "acrobot": 200, "mountaincar": 400}


class ReportError(Exception):
    """Bad input for the report (reported as one line, exit code 2)."""


# --------------------------------------------------------------------------- loading


def discover_runs(dirs: Iterable[str | os.PathLike]) -> list[Path]:
    """Every directory under ``dirs`` (recursively, the dirs themselves included) that
    holds ``.hydra/config.yaml``; sorted, duplicates removed. Raises :class:`ReportError`
    for a path that does not exist or holds no run."""
    found: dict[Path, Path] = {}  # resolved (to drop duplicates) -> as given (for the tables)
    for d in dirs:
        root = Path(d)
        if not root.exists():
            raise ReportError(f"no such directory: {d}")
        if not root.is_dir():
            raise ReportError(f"not a directory: {d}")
        here: list[Path] = []
        for cur, subdirs, _files in os.walk(root):
            if (Path(cur) / ".hydra" / "config.yaml").is_file() and not _is_lanes_job(Path(cur)):
                here.append(Path(cur))
            subdirs[:] = sorted(s for s in subdirs if not s.startswith("."))
        if not here:
            raise ReportError(f"no run directories (holding .hydra/config.yaml) under: {d}")
        for p in here:
            found.setdefault(p.resolve(), p)
    return sorted(found.values(), key=lambda p: _natural_key(str(p)))


def _is_lanes_job(run_dir: Path) -> bool:
    """A job of ``seed=[...]`` lanes that did not fail: its runs are its ``seed=<s>/`` directories."""
    if (run_dir / "FAILED").exists():
        return False
    from omegaconf import ListConfig, OmegaConf

    try:
        return isinstance(
            OmegaConf.load(run_dir / ".hydra" / "config.yaml").get("seed"), ListConfig
        )
    except Exception:  # noqa: BLE001 - an unreadable config is reported as a failed run
        return False


def _natural_key(s: str) -> list:
    """Sort ``sweep/2`` before ``sweep/10``."""
    import re

    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _normalize(v: Any) -> Any:
    """Config value -> hashable scalar: numeric strings (``"1e5"``) become numbers,
    integral floats become ints, nodes become their YAML-ish string."""
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return int(f) if f.is_integer() and abs(f) < 1e15 else f
    if isinstance(v, str):
        s = v.strip()
        for conv in (int, float):
            try:
                return _normalize(conv(s))
            except ValueError:
                pass
        return s
    return str(v)


def _read_config(run_dir: Path, keys: Sequence[str]) -> tuple[dict[str, Any], str | None]:
    """Selected keys of ``.hydra/config.yaml`` (missing -> None) and an error or None."""
    from omegaconf import ListConfig, OmegaConf

    try:
        cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    except Exception as e:  # noqa: BLE001 - any parse error makes the run unreadable
        return {}, f"unreadable .hydra/config.yaml: {type(e).__name__}: {_first_line(str(e))}"
    out: dict[str, Any] = {}
    for col, path in keys_to_paths(keys).items():
        try:
            v = OmegaConf.select(cfg, path, default=None, throw_on_resolution_failure=False)
        except Exception:  # noqa: BLE001
            v = None
        if isinstance(v, ListConfig):  # e.g. the seeds of a lanes job: [1, 2]
            v = str(OmegaConf.to_container(v, resolve=False))
        elif v is not None and OmegaConf.is_config(v):
            v = OmegaConf.to_yaml(v, resolve=False).strip()
        out[col] = _normalize(v)
    return out, None


def keys_to_paths(keys: Sequence[str]) -> dict[str, str]:
    """Column name -> dotted config key, for the standard columns plus ``keys``."""
    paths = dict(_CONFIG_PATHS)
    for k in keys:
        paths.setdefault(k, k)
    return paths


def _read_overrides(run_dir: Path) -> str:
    p = run_dir / ".hydra" / "overrides.yaml"
    if not p.is_file():
        return ""
    try:
        import yaml

        items = yaml.safe_load(p.read_text()) or []
        return " ".join(str(x) for x in items) if isinstance(items, list) else str(items)
    except Exception:  # noqa: BLE001 - overrides are informative only
        return ""


def _first_line(text: str) -> str:
    for line in text.splitlines():
        if line.strip():
            return line.strip()
    return ""


def _read_failed(run_dir: Path) -> str | None:
    p = run_dir / "FAILED"
    if not p.exists():
        return None
    try:
        return _first_line(p.read_text(errors="replace")) or "(FAILED file is empty)"
    except OSError as e:
        return f"(FAILED file unreadable: {e})"


def _read_eval(run_dir: Path) -> tuple[pd.DataFrame | None, str | None]:
    """Valid evaluation rows (sorted by episode, duplicate episodes keep the last
    written) or None, and the problem if any."""
    p = run_dir / "eval.csv"
    if not p.is_file():
        return None, "no eval.csv"
    if p.stat().st_size == 0:
        return None, "eval.csv is empty"
    try:
        ev = pd.read_csv(p)
    except pd.errors.EmptyDataError:
        return None, "eval.csv is empty"
    except Exception as e:  # noqa: BLE001
        return None, f"eval.csv unreadable: {type(e).__name__}: {_first_line(str(e))}"
    ev.columns = [str(c).strip() for c in ev.columns]
    missing = [c for c in ("episode", "return_smoothed") if c not in ev.columns]
    if missing:
        return None, f"eval.csv lacks column(s) {', '.join(missing)}"
    for c in EVAL_COLUMNS:
        ev[c] = pd.to_numeric(ev[c], errors="coerce") if c in ev.columns else np.nan
    ev = ev[list(EVAL_COLUMNS)]
    ev = ev.dropna(subset=["episode", "return_smoothed"])  # e.g. a half-written last line
    if ev.empty:
        return None, "eval.csv has no evaluation rows"
    ev["episode"] = ev["episode"].astype(int)
    ev = ev.drop_duplicates("episode", keep="last").sort_values("episode")
    return ev.reset_index(drop=True), None


def load_run(run_dir: str | os.PathLike, keys: Sequence[str] = ()) -> pd.DataFrame:
    """One run directory -> its evaluation rows, each carrying the run's keys and
    ``run_dir``, ``status`` (complete | incomplete | failed) and ``reason``. A run with
    no readable evaluation is one row with NaN evaluation fields."""
    run_dir = Path(run_dir)
    info, cfg_err = _read_config(run_dir, keys)
    ev, ev_err = _read_eval(run_dir)
    failed = _read_failed(run_dir)

    status, reason = "complete", ""
    if cfg_err:
        status, reason = "failed", cfg_err
    elif info.get("env") is None or info.get("algo") is None or info.get("buffer") is None:
        absent = [p for c, p in _CONFIG_PATHS.items() if c in CELL_KEYS and info.get(c) is None]
        status, reason = "failed", f"config lacks {', '.join(absent)}"
    elif ev_err:
        status, reason = ("failed" if failed or ev_err == "no eval.csv" else "incomplete"), ev_err
    else:
        last = int(ev["episode"].iloc[-1])
        episodes, budget = info.get("episodes"), info.get("frame_budget")
        spent = isinstance(budget, (int, float)) and ev["frames"].iloc[-1] >= budget
        if not isinstance(episodes, (int, float)):
            status, reason = "incomplete", "config lacks a numeric episodes"
        elif last < episodes and not spent:
            status = "failed" if failed else "incomplete"
            reason = f"last evaluation at episode {last} of {int(episodes)}"
    if failed is not None:
        if status == "complete":
            reason = f"complete, but a FAILED file says: {failed}"
        else:
            reason = f"{reason}; FAILED: {failed}"

    meta = {
        "run_dir": str(run_dir),
        "status": status,
        "reason": reason,
        "overrides": _read_overrides(run_dir),
    }
    for col in keys_to_paths(keys):
        meta[col] = info.get(col)
    if ev is None:
        ev = pd.DataFrame({c: [np.nan] for c in EVAL_COLUMNS})
    for col, v in meta.items():
        ev[col] = pd.Series([v] * len(ev), dtype=object, index=ev.index)
    ordered = [c for c in RUN_COLUMNS if c in ev.columns]
    ordered += [c for c in meta if c not in ordered]
    return ev[ordered + list(EVAL_COLUMNS)]


def load_runs(
    dirs: str | os.PathLike | Iterable[str | os.PathLike], keys: Sequence[str] = ()
) -> pd.DataFrame:
    """All runs under ``dirs`` -> one row per evaluation (columns: :data:`RUN_COLUMNS`,
    any extra dotted config ``keys``, then :data:`EVAL_COLUMNS`). Runs without a readable
    evaluation keep one row with NaN evaluation fields so that they can be listed."""
    if isinstance(dirs, (str, os.PathLike)):
        dirs = [dirs]
    frames = [load_run(p, keys) for p in discover_runs(dirs)]
    df = pd.concat(frames, ignore_index=True)
    for c in ("episode", "frames"):
        df[c] = df[c].astype("Int64") if df[c].isna().any() else df[c].astype(int)
    return df


# --------------------------------------------------------------------------- statistics


def bootstrap_ci(
    values: Sequence[float], confidence: float = 0.95, seed: int = 0, n_resamples: int = 9999
) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean (``scipy.stats.bootstrap``, fixed seed);
    ``(nan, nan)`` with fewer than 2 values - a CI is never invented from one seed."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if x.size < 2:
        return math.nan, math.nan
    if np.all(x == x[0]):
        return float(x[0]), float(x[0])
    gen = np.random.default_rng(seed)
    seed_kw = (
        {"rng": gen}
        if "rng" in inspect.signature(stats.bootstrap).parameters
        else {"random_state": gen}
    )
    res = stats.bootstrap(
        (x,),
        np.mean,
        confidence_level=confidence,
        method="percentile",
        n_resamples=n_resamples,
        vectorized=True,
        **seed_kw,
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def _in_budget(df: pd.DataFrame) -> pd.DataFrame:
    """Complete runs' evaluations up to the configured ``episodes``."""
    d = df[(df["status"] == "complete") & df["episode"].notna()]
    return d[d["episode"].astype(float) <= d["episodes"].astype(float)]


def run_table(df: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its keys, status, reason, n_evals, ``final`` (last
    ``return_smoothed`` within the configured episodes) and ``auc`` (mean of
    ``return_smoothed`` over those evaluations); NaN for runs that are not complete."""
    key_cols = [c for c in df.columns if c not in EVAL_COLUMNS]
    runs = df.drop_duplicates("run_dir")[key_cols].set_index("run_dir")
    good = _in_budget(df).sort_values(["run_dir", "episode"])
    g = good.groupby("run_dir")["return_smoothed"]
    runs["n_evals"] = g.size().reindex(runs.index).fillna(0).astype(int)
    runs["final"] = g.last().reindex(runs.index).astype(float)
    runs["auc"] = g.mean().reindex(runs.index).astype(float)
    return runs.reset_index()


def _present_keys(df: pd.DataFrame, keys: Iterable[str]) -> list[str]:
    return [k for k in keys if k in df.columns]


def swept_keys(df: pd.DataFrame, candidates: Sequence[str] = ABLATION_KEYS) -> list[str]:
    """The candidate keys whose value varies inside at least one env x buffer x algo cell
    (over all runs with a readable config, failed ones included)."""
    runs = df.drop_duplicates("run_dir")
    runs = runs[runs["env"].notna() & runs["algo"].notna() & runs["buffer"].notna()]
    out = []
    for k in _present_keys(runs, candidates):
        vals = runs[list(CELL_KEYS)].assign(_v=runs[k].map(_hashable))
        if (vals.groupby(list(CELL_KEYS), dropna=False)["_v"].nunique(dropna=False) > 1).any():
            out.append(k)
    return out


def _hashable(v: Any) -> Any:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    return v


def _order(value: Any, order: list) -> tuple:
    if value in order:
        return (0, order.index(value), "")
    return (1, 0, str(value))


def _value_key(v: Any) -> tuple:
    v = _hashable(v)
    if v is None:
        return (2, 0.0, "")
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (0, float(v), "")
    return (1, 0.0, str(v))


def _group_sort_key(row: tuple, extra: Sequence[str]) -> tuple:
    env, buf, algo, *rest = row
    return (
        _order(env, _ENV_ORDER),
        _order(buf, _BUFFER_ORDER),
        _order(algo, _ALGO_ORDER),
        *(_value_key(v) for v in rest),
    )


def _resolve_group_by(df: pd.DataFrame, group_by: Sequence[str] | None) -> list[str]:
    if group_by is None:
        return swept_keys(df)
    extra = [k for k in group_by if k not in CELL_KEYS]
    missing = [k for k in extra if k not in df.columns]
    if missing:
        raise ReportError(
            f"--group-by key(s) not loaded: {', '.join(missing)} "
            "(pass them to load_runs(..., keys=...))"
        )
    absent = [k for k in extra if df[k].map(_hashable).isna().all()]
    if absent:
        raise ReportError(f"--group-by key(s) in no run's config: {', '.join(absent)}")
    return list(dict.fromkeys(extra))


def summarize(df: pd.DataFrame, group_by: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per group (env, buffer, algo, the swept keys or ``group_by``): n_seeds
    (complete runs), seeds, n_not_complete, final smoothed return and normalized AUC
    (mean, sample std, 95% bootstrap CI low/high; CI NaN for n < 2), and ``paper_final``
    (the paper's Figure 2 at the last episode, approximate; NaN where it has none,
    where the runs' ``episodes`` is not the paper's length, :data:`PAPER_EPISODES`, and
    in an ablation: a cell whose grouping keys vary holds runs at other settings than
    Figure 2's, and Figure 2's value is not theirs).
    ``df.attrs['group_by']`` names the extra keys used."""
    extra = _resolve_group_by(df, group_by)
    runs = run_table(df)
    runs = runs[runs["env"].notna() & runs["algo"].notna() & runs["buffer"].notna()]
    keys = [*CELL_KEYS, *extra]
    groups: dict[tuple, list[int]] = {}
    for i, row in runs.iterrows():
        groups.setdefault(tuple(_hashable(row[k]) for k in keys), []).append(i)
    groups_per_cell = collections.Counter(gkey[: len(CELL_KEYS)] for gkey in groups)

    rows = []
    for gkey in sorted(groups, key=lambda r: _group_sort_key(r, extra)):
        members = runs.loc[groups[gkey]]
        done = members[members["status"] == "complete"]
        final = done["final"].to_numpy(float)
        auc = done["auc"].to_numpy(float)
        row = dict(zip(keys, gkey))
        row["n_seeds"] = len(done)
        row["seeds"] = " ".join(str(s) for s in sorted(done["seed"], key=_value_key))
        row["n_not_complete"] = len(members) - len(done)
        for name, x in (("final", final), ("auc", auc)):
            lo, hi = bootstrap_ci(x)
            row[f"{name}_mean"] = float(np.mean(x)) if x.size else math.nan
            row[f"{name}_std"] = float(np.std(x, ddof=1)) if x.size > 1 else math.nan
            row[f"{name}_ci_low"], row[f"{name}_ci_high"] = lo, hi
        lengths = set(done["episodes"]) if len(done) else set(members["episodes"])
        # the paper's prioritized panels were made with its own buffer: paper_prioritized's too
        figure2_buffer = "prioritized" if gkey[1] == "paper_prioritized" else gkey[1]
        paper = PAPER_FIGURE2_FINAL.get((gkey[0], figure2_buffer, gkey[2]), math.nan)
        at_paper_settings = (
            lengths == {PAPER_EPISODES.get(gkey[0])}
            and groups_per_cell[gkey[: len(CELL_KEYS)]] == 1
        )
        row["paper_final"] = paper if at_paper_settings else math.nan
        rows.append(row)
    out = pd.DataFrame(
        rows,
        columns=[
            *keys,
            "n_seeds",
            "seeds",
            "n_not_complete",
            "final_mean",
            "final_std",
            "final_ci_low",
            "final_ci_high",
            "auc_mean",
            "auc_std",
            "auc_ci_low",
            "auc_ci_high",
            "paper_final",
        ],
    )
    out.attrs["group_by"] = extra
    return out


def difference_ci(
    a: Sequence[float],
    b: Sequence[float],
    confidence: float = 0.95,
    seed: int = 0,
    n_resamples: int = 9999,
) -> tuple[float, float]:
    """Percentile-bootstrap CI of ``mean(a) - mean(b)``, the seeds of each resampled
    independently (``scipy.stats.bootstrap``, fixed seed); NaN unless both have 2 values."""
    from scipy import stats

    x, y = (np.asarray(v, dtype=float) for v in (a, b))
    if x.size < 2 or y.size < 2:
        return math.nan, math.nan
    if np.all(x == x[0]) and np.all(y == y[0]):
        return float(x[0] - y[0]), float(x[0] - y[0])
    gen = np.random.default_rng(seed)
    seed_kw = (
        {"rng": gen}
        if "rng" in inspect.signature(stats.bootstrap).parameters
        else {"random_state": gen}
    )
    res = stats.bootstrap(
        (x, y),
        lambda u, v, axis: u.mean(axis) - v.mean(axis),
        confidence_level=confidence,
        method="percentile",
        n_resamples=n_resamples,
        vectorized=True,
        **seed_kw,
    )
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def versus(
    df: pd.DataFrame, algo: str = "dqbs", baseline: str = "dqn", *, between: str = "algo"
) -> pd.DataFrame:
    """``algo`` against ``baseline`` per env x buffer, for final and AUC: both means, their
    difference with its 95% bootstrap CI (:func:`difference_ci`) and the probability of
    improvement P(a seed of ``algo`` ends above a seed of ``baseline``), the Mann-Whitney
    U statistic over n_a * n_b (ties count half). Cells lacking either side are left out.
    Raises :class:`ReportError` where an ablation key varies inside a cell: its seeds
    would not be one sample.

    ``between="buffer"``: ``algo`` and ``baseline`` are two buffers, compared per env x
    algorithm (the table's ``buffer`` column then holds the algorithm, ``algo`` and
    ``baseline`` the buffers)."""
    from scipy import stats

    if between not in ("algo", "buffer"):
        raise ValueError(f"between={between!r} is invalid: 'algo' or 'buffer'.")
    within = "buffer" if between == "algo" else "algo"
    within_order = _BUFFER_ORDER if within == "buffer" else _ALGO_ORDER

    swept = swept_keys(df)
    if swept:
        raise ReportError(
            f"versus() pools a cell's seeds, but {', '.join(swept)} vary inside "
            "a cell (an ablation); select one setting of it first"
        )
    runs = run_table(df)
    runs = runs[runs["status"] == "complete"]
    rows = []
    cells = runs[["env", within]].drop_duplicates().itertuples(index=False)
    for env, buf in sorted(
        cells, key=lambda c: (_order(c[0], _ENV_ORDER), _order(c[1], within_order))
    ):
        cell = runs[(runs["env"] == env) & (runs[within] == buf)]
        ours, base = cell[cell[between] == algo], cell[cell[between] == baseline]
        if ours.empty or base.empty:
            continue
        for metric in ("final", "auc"):
            x, y = ours[metric].to_numpy(float), base[metric].to_numpy(float)
            lo, hi = difference_ci(x, y)
            u = stats.mannwhitneyu(x, y, alternative="two-sided").statistic
            rows.append(
                {
                    "env": env,
                    "buffer": buf,
                    "metric": metric,
                    "algo": algo,
                    "baseline": baseline,
                    "n_algo": x.size,
                    "n_baseline": y.size,
                    "algo_mean": x.mean(),
                    "baseline_mean": y.mean(),
                    "difference": x.mean() - y.mean(),
                    "ci_low": lo,
                    "ci_high": hi,
                    "p_improvement": float(u) / (x.size * y.size),
                    "verdict": verdict(lo, hi),
                }
            )
    return pd.DataFrame(
        rows,
        columns=[
            "env",
            "buffer",
            "metric",
            "algo",
            "baseline",
            "n_algo",
            "n_baseline",
            "algo_mean",
            "baseline_mean",
            "difference",
            "ci_low",
            "ci_high",
            "p_improvement",
            "verdict",
        ],
    )


def verdict(ci_low: float, ci_high: float) -> str:
    """``better`` / ``worse`` where the 95% CI of a difference lies above / below 0, else
    ``not separated`` (``-`` without a CI)."""
    if not (np.isfinite(ci_low) and np.isfinite(ci_high)):
        return "-"
    return "better" if ci_low > 0 else "worse" if ci_high < 0 else "not separated"


def _versus_table(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`versus` of DQBS against each other algorithm of a comparison sweep, by env,
    buffer, baseline (DQN first); empty for an ablation (it has no such table)."""
    if swept_keys(df):
        return pd.DataFrame()
    baselines = [a for a in _ALGO_ORDER if a != "dqbs"]
    table = pd.concat([versus(df, "dqbs", b) for b in baselines], ignore_index=True)
    if table.empty:
        return table
    key = table.apply(
        lambda r: (
            _order(r["env"], _ENV_ORDER),
            _order(r["buffer"], _BUFFER_ORDER),
            _order(r["baseline"], baselines),
        ),
        axis=1,
    )
    return table.iloc[sorted(range(len(table)), key=lambda i: key.iloc[i])].reset_index(drop=True)


def _paper_buffer_table(df: pd.DataFrame) -> pd.DataFrame:
    """:func:`versus` of ``buffer=paper_prioritized`` (the paper code's prioritized replay)
    against ``buffer=prioritized`` (standard PER) per env x algorithm; empty unless the runs
    hold both, or for an ablation."""
    if swept_keys(df) or not {"paper_prioritized", "prioritized"} <= set(df["buffer"]):
        return pd.DataFrame()
    return versus(df, "paper_prioritized", "prioritized", between="buffer")


def _versus_csv(frame: pd.DataFrame) -> pd.DataFrame:
    columns = ("algo_mean", "baseline_mean", "difference", "ci_low", "ci_high", "p_improvement")
    return frame.round({c: 2 for c in columns})


# --------------------------------------------------------------------------- rliable statistics
# Agarwal et al. 2021 (torchrl_dqbs.train.stats): mean and IQM with stratified bootstrap CIs,
# probability of improvement, normalized aggregates across envs, performance profiles.

#: Bootstrap resamples of the rliable statistics (rliable's own default is 50000 for
#: aggregates and 2000 for profiles; ``--reps`` sets it).
DEFAULT_REPS = 2000
METRICS: tuple[str, ...] = ("final", "auc")


def _require_rliable() -> None:
    try:
        import rliable.library
        import rliable.metrics  # noqa: F401
    except ImportError as e:
        raise ReportError(
            f"the report's statistics need rliable ({e}): "
            "pip install -e '.[report]' -c constraints.txt"
        ) from None


def _complete_runs(df: pd.DataFrame, extra: Sequence[str]) -> pd.DataFrame:
    runs = run_table(df)
    runs = runs[
        (runs["status"] == "complete")
        & runs["env"].notna()
        & runs["algo"].notna()
        & runs["buffer"].notna()
    ].copy()
    keys = [*CELL_KEYS, *extra]
    runs["_gkey"] = [tuple(_hashable(r[k]) for k in keys) for _, r in runs.iterrows()]
    return runs


def _setting(gkey: tuple, extra: Sequence[str]) -> str:
    return " ".join(f"{k}={_fmt_value(v)}" for k, v in zip(extra, gkey[len(CELL_KEYS) :]))


def cell_statistics(
    df: pd.DataFrame, group_by: Sequence[str] | None = None, reps: int = DEFAULT_REPS
) -> pd.DataFrame:
    """Per group (env, buffer, algo, the swept keys) and metric (final, auc): n_seeds, mean
    and IQM of the complete seeds with their 95% percentile bootstrap CIs over seeds
    (:func:`torchrl_dqbs.train.stats.interval_estimates`, rliable; one task, so the
    stratified bootstrap is the plain one; NaN for one seed)."""
    from torchrl_dqbs.train import stats

    extra = _resolve_group_by(df, group_by)
    runs = _complete_runs(df, extra)
    rows = []
    for gkey in sorted(runs["_gkey"].unique(), key=lambda r: _group_sort_key(r, extra)):
        members = runs[runs["_gkey"] == gkey]
        for metric in METRICS:
            est = stats.interval_estimates(members[metric].to_numpy(float), reps=reps)
            row = dict(zip([*CELL_KEYS, *extra], gkey))
            row.update(metric=metric, n_seeds=len(members))
            for name, (p, lo, hi) in est.items():
                row[name], row[f"{name}_ci_low"], row[f"{name}_ci_high"] = p, lo, hi
            rows.append(row)
    cols = [
        *CELL_KEYS,
        *extra,
        "metric",
        "n_seeds",
        "mean",
        "mean_ci_low",
        "mean_ci_high",
        "iqm",
        "iqm_ci_low",
        "iqm_ci_high",
    ]
    out = pd.DataFrame(rows, columns=cols)
    out.attrs["group_by"] = extra
    return out


def _improvement_pairs(gkeys: Sequence[tuple], extra: Sequence[str], algo: str) -> list:
    """(A, B) pairs of one cell's groups: A is ``algo`` (at any setting), B any other group;
    two settings of ``algo`` are paired once, in sort order."""
    order = sorted(gkeys, key=lambda r: _group_sort_key(r, extra))
    pairs = []
    for i, a in enumerate(order):
        if a[2] != algo:
            continue
        for j, b in enumerate(order):
            if b == a or (b[2] == algo and j < i):
                continue
            pairs.append((a, b))
    return pairs


def improvement(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    algo: str = "dqbs",
    reps: int = DEFAULT_REPS,
) -> pd.DataFrame:
    """Probability of improvement per env x buffer and metric: P(a seed of ``algo`` (at each
    swept setting) ends above a seed of each other group of the cell) + 0.5 P(tie), over
    all seed pairs, with its 95% bootstrap CI (each side's seeds resampled independently;
    :func:`torchrl_dqbs.train.stats.probability_of_improvement_ci`, rliable; NaN unless
    both sides have 2 seeds)."""
    from torchrl_dqbs.train import stats

    extra = _resolve_group_by(df, group_by)
    runs = _complete_runs(df, extra)
    rows = []
    cells = sorted(
        {g[:2] for g in runs["_gkey"]},
        key=lambda c: (_order(c[0], _ENV_ORDER), _order(c[1], _BUFFER_ORDER)),
    )
    for env, buf in cells:
        here = runs[(runs["env"] == env) & (runs["buffer"] == buf)]
        for a, b in _improvement_pairs(list(here["_gkey"].unique()), extra, algo):
            xa, xb = here[here["_gkey"] == a], here[here["_gkey"] == b]
            for metric in METRICS:
                p, lo, hi = stats.probability_of_improvement_ci(
                    xa[metric].to_numpy(float), xb[metric].to_numpy(float), reps=reps
                )
                rows.append(
                    {
                        "env": env,
                        "buffer": buf,
                        "metric": metric,
                        "algo": a[2],
                        "algo_setting": _setting(a, extra),
                        "baseline": b[2],
                        "baseline_setting": _setting(b, extra),
                        "n_algo": len(xa),
                        "n_baseline": len(xb),
                        "p_improvement": p,
                        "ci_low": lo,
                        "ci_high": hi,
                    }
                )
    return pd.DataFrame(
        rows,
        columns=[
            "env",
            "buffer",
            "metric",
            "algo",
            "algo_setting",
            "baseline",
            "baseline_setting",
            "n_algo",
            "n_baseline",
            "p_improvement",
            "ci_low",
            "ci_high",
        ],
    )


def normalization(df: pd.DataFrame, best: Mapping[str, float] | None = None) -> pd.DataFrame:
    """Per env of the complete runs: the random policy's return (measured,
    :data:`torchrl_dqbs.train.stats.RANDOM_POLICY_RETURN`), the best reachable return and
    where it comes from: ``best`` (e.g. a literature value given with ``--best``), else the
    exact value where known (:data:`~torchrl_dqbs.train.stats.BEST_RETURN`, CartPole), else
    the best final return observed over all complete runs of that env in these data.
    ``usable`` is False where the env has no random-policy value or best <= random."""
    from torchrl_dqbs.train import stats

    best = dict(best or {})
    runs = _complete_runs(df, [])
    rows = []
    for env in sorted(runs["env"].unique(), key=lambda e: _order(e, _ENV_ORDER)):
        finals = runs.loc[runs["env"] == env, "final"].to_numpy(float)
        rnd = stats.RANDOM_POLICY_RETURN.get(env)
        if env in best:
            b, src = float(best[env]), "given (--best)"
        elif stats.BEST_RETURN.get(env) is not None:
            b, src = float(stats.BEST_RETURN[env]), "exact: 200 steps of +1 at gamma 0.999"
        else:
            b, src = (
                float(np.max(finals)),
                (
                    f"best final return observed over the {finals.size} "
                    "complete run(s) of this env in these data"
                ),
            )
        rows.append(
            {
                "env": env,
                "random": rnd[0] if rnd else math.nan,
                "random_ci_low": rnd[1] if rnd else math.nan,
                "random_ci_high": rnd[2] if rnd else math.nan,
                "random_episodes": rnd[3] if rnd else 0,
                "best": b,
                "best_source": src,
                "usable": bool(rnd) and b > rnd[0],
            }
        )
    return pd.DataFrame(
        rows,
        columns=[
            "env",
            "random",
            "random_ci_low",
            "random_ci_high",
            "random_episodes",
            "best",
            "best_source",
            "usable",
        ],
    )


def normalized_runs(
    df: pd.DataFrame, group_by: Sequence[str] | None = None, best: Mapping[str, float] | None = None
) -> pd.DataFrame:
    """The complete runs of the usable envs (:func:`normalization`) with ``final_norm`` and
    ``auc_norm``: (return - random) / (best - random)."""
    from torchrl_dqbs.train import stats

    extra = _resolve_group_by(df, group_by)
    runs = _complete_runs(df, extra)
    norm = normalization(df, best).set_index("env")
    runs = runs[
        runs["env"].map(lambda e: bool(norm.loc[e, "usable"]) if e in norm.index else False)
    ].copy()
    for metric in METRICS:
        runs[f"{metric}_norm"] = [
            float(stats.normalize(v, norm.loc[e, "random"], norm.loc[e, "best"]))
            for e, v in zip(runs["env"], runs[metric])
        ]
    runs.attrs["group_by"] = extra
    return runs


def _score_matrix(
    members: pd.DataFrame, column: str, envs: Sequence[Any]
) -> tuple[np.ndarray, int, list[int]]:
    """(runs, envs) matrix of ``column``; each env keeps its first n seeds (sorted), n the
    smallest seed count among ``envs`` (rliable's bootstrap needs a rectangle)."""
    per_env = [
        members[members["env"] == e].sort_values("seed", key=lambda s: s.map(_value_key))
        for e in envs
    ]
    counts = [len(p) for p in per_env]
    n = min(counts)
    return np.column_stack([p[column].to_numpy(float)[:n] for p in per_env]), n, counts


def _profile_key(gkey: tuple) -> tuple:
    """Across envs a group is (buffer, algo, *swept values)."""
    return gkey[1:]


def aggregate(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    best: Mapping[str, float] | None = None,
    reps: int = DEFAULT_REPS,
) -> pd.DataFrame:
    """Across envs, per buffer x algo (x swept keys) and metric, on normalized scores
    (:func:`normalized_runs`): mean, IQM and optimality gap (mean shortfall below 1) of
    all runs of all envs, with 95% stratified bootstrap CIs (runs resampled within each env;
    rliable). ``n_runs`` seeds per env enter (``n_runs_available`` lists each env's count:
    where they differ each env keeps its first ``n_runs`` seeds in sorted order)."""
    from torchrl_dqbs.train import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    funcs = {"mean": stats.mean, "iqm": stats.iqm, "optimality_gap": stats.optimality_gap}
    keys = ["buffer", "algo", *extra]
    rows = []
    groups = sorted(
        {_profile_key(g) for g in runs["_gkey"]}, key=lambda r: _group_sort_key((None, *r), extra)
    )
    for pkey in groups:
        members = runs[runs["_gkey"].map(_profile_key) == pkey]
        envs = sorted(members["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
        for metric in METRICS:
            m, n, counts = _score_matrix(members, f"{metric}_norm", envs)
            est = stats.interval_estimates(m, funcs, reps=reps)
            row = dict(zip(keys, pkey))
            row.update(
                metric=metric,
                envs=" ".join(map(str, envs)),
                n_envs=len(envs),
                n_runs=n,
                n_runs_available=" ".join(map(str, counts)),
            )
            for name, (p, lo, hi) in est.items():
                row[name], row[f"{name}_ci_low"], row[f"{name}_ci_high"] = p, lo, hi
            rows.append(row)
    cols = [*keys, "metric", "envs", "n_envs", "n_runs", "n_runs_available"]
    cols += [f"{k}{s}" for k in funcs for s in ("", "_ci_low", "_ci_high")]
    out = pd.DataFrame(rows, columns=cols)
    out.attrs["group_by"] = extra
    return out


def aggregate_improvement(
    df: pd.DataFrame,
    group_by: Sequence[str] | None = None,
    algo: str = "dqbs",
    reps: int = DEFAULT_REPS,
    best: Mapping[str, float] | None = None,
) -> pd.DataFrame:
    """Across envs, per buffer and metric: P(``algo`` > each other group) averaged over the
    envs both ran (rliable's average probability of improvement), with its 95% stratified
    independent bootstrap CI. Scale-free: the same on raw and normalized returns."""
    from torchrl_dqbs.train import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    rows = []
    for buf in sorted(runs["buffer"].unique(), key=lambda b: _order(b, _BUFFER_ORDER)):
        here = runs[runs["buffer"] == buf]
        pseudo = sorted(
            {(None, *_profile_key(g)) for g in here["_gkey"]},
            key=lambda r: _group_sort_key(r, extra),
        )
        for a, b in _improvement_pairs(pseudo, extra, algo):
            xa = here[here["_gkey"].map(_profile_key) == a[1:]]
            xb = here[here["_gkey"].map(_profile_key) == b[1:]]
            envs = sorted(set(xa["env"]) & set(xb["env"]), key=lambda e: _order(e, _ENV_ORDER))
            if not envs:
                continue
            for metric in METRICS:
                ma, na, _ = _score_matrix(xa, f"{metric}_norm", envs)
                mb, nb, _ = _score_matrix(xb, f"{metric}_norm", envs)
                p, lo, hi = stats.probability_of_improvement_ci(ma, mb, reps=reps)
                rows.append(
                    {
                        "buffer": buf,
                        "metric": metric,
                        "algo": a[2],
                        "algo_setting": _setting(a, extra),
                        "baseline": b[2],
                        "baseline_setting": _setting(b, extra),
                        "envs": " ".join(map(str, envs)),
                        "n_algo": na,
                        "n_baseline": nb,
                        "p_improvement": p,
                        "ci_low": lo,
                        "ci_high": hi,
                    }
                )
    return pd.DataFrame(
        rows,
        columns=[
            "buffer",
            "metric",
            "algo",
            "algo_setting",
            "baseline",
            "baseline_setting",
            "envs",
            "n_algo",
            "n_baseline",
            "p_improvement",
            "ci_low",
            "ci_high",
        ],
    )


def incomplete_runs(df: pd.DataFrame) -> pd.DataFrame:
    """The runs that are not complete: run_dir, status, reason and their keys."""
    runs = run_table(df)
    cols = ["run_dir", "status", "reason", "env", "buffer", "algo", "seed", "n_evals"]
    return runs.loc[runs["status"] != "complete", cols].reset_index(drop=True)


# --------------------------------------------------------------------------- figures


def env_label(env: Any) -> str:
    return ENV_LABELS.get(env, str(env))


def algo_label(algo: Any) -> str:
    return ALGO_LABELS.get(algo, str(algo))


def _fmt_value(v: Any) -> str:
    v = _hashable(v)
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _group_curves(df: pd.DataFrame, keys: Sequence[str]):
    """(group key tuple, episodes, mean, std, n) per group of complete runs, sorted."""
    d = _in_budget(df)
    groups: dict[tuple, pd.DataFrame] = {}
    for _, part in d.groupby("run_dir", sort=False):
        first = part.iloc[0]
        groups.setdefault(tuple(_hashable(first[k]) for k in keys), []).append(part)
    out = []
    extra = keys[3:]
    for gkey in sorted(groups, key=lambda r: _group_sort_key(r, extra)):
        wide = pd.concat(
            [
                p.set_index("episode")["return_smoothed"].rename(i)
                for i, p in enumerate(groups[gkey])
            ],
            axis=1,
        ).sort_index()
        full = wide.dropna()  # the episodes every seed evaluated
        wide = full if len(full) else wide
        vals = wide.to_numpy(float)
        mean = np.nanmean(vals, axis=1)
        std = np.nanstd(vals, axis=1)  # population std (ddof=0), as numpy.std
        out.append((gkey, wide.index.to_numpy(float), mean, std, len(groups[gkey])))
    return out


def _cells(df: pd.DataFrame) -> tuple[list, list]:
    runs = df.drop_duplicates("run_dir")
    runs = runs[runs["status"] == "complete"]
    envs = sorted(runs["env"].dropna().unique(), key=lambda e: _order(e, _ENV_ORDER))
    bufs = sorted(runs["buffer"].dropna().unique(), key=lambda b: _order(b, _BUFFER_ORDER))
    return envs, bufs


def _line_label(gkey: tuple, extra: Sequence[str], n: int, with_algo: bool = True) -> str:
    parts = [algo_label(gkey[2])] if with_algo else []
    parts += [f"{k}={_fmt_value(v)}" for k, v in zip(extra, gkey[3:])]
    return f"{' '.join(parts)} (n={n})"


def _style_panel(ax, df: pd.DataFrame, env: Any, buf: Any, suffix: str = "") -> None:
    ax.set_title(f"{env_label(env)} / {buf} replay{suffix}")
    ax.set_xlabel("episode")
    gammas = sorted(df.loc[df["env"] == env, "eval_gamma"].dropna().unique())
    discount = ", ".join(f"{g:g}" for g in gammas) or "0.999"  # the trainer's default
    ax.set_ylabel(f"smoothed greedy return (gamma {discount})")
    ax.grid(True, alpha=0.3)


def plot_comparison(
    df: pd.DataFrame, path: str | os.PathLike | None = None, group_by: Sequence[str] | None = None
):
    """The paper's Figure 2 form: one panel per env x buffer (rows env, columns buffer),
    mean ``return_smoothed`` over seeds with a +-1 std band, one line per group (algo,
    plus the swept keys if any), complete runs only. Saved as PNG to ``path`` if given;
    returns the :class:`~matplotlib.figure.Figure`."""
    from matplotlib.figure import Figure

    extra = _resolve_group_by(df, group_by)
    keys = [*CELL_KEYS, *extra]
    envs, bufs = _cells(df)
    if not envs:
        raise ReportError("no complete run to plot")
    curves = _group_curves(df, keys)
    fig = Figure(figsize=(5.2 * len(bufs), 3.8 * len(envs)), layout="constrained")
    axes = fig.subplots(len(envs), len(bufs), squeeze=False)
    colors = _colors([c[0] for c in curves], extra)
    for r, env in enumerate(envs):
        for c, buf in enumerate(bufs):
            ax = axes[r][c]
            mine = [cv for cv in curves if cv[0][0] == env and cv[0][1] == buf]
            if not mine:
                ax.set_axis_off()
                ax.text(
                    0.5,
                    0.5,
                    f"{env_label(env)} / {buf} replay:\nno complete run",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                )
                continue
            for gkey, x, mean, std, n in mine:
                col = colors[gkey]
                ax.plot(x, mean, color=col, lw=1.6, label=_line_label(gkey, extra, n))
                ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.2, lw=0)
            _style_panel(ax, df, env, buf)
            ax.legend(fontsize="small", loc="best")
    fig.suptitle("mean over seeds, band +-1 std")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def _colors(gkeys: list[tuple], extra: Sequence[str]) -> dict[tuple, Any]:
    """Per algorithm a fixed colour without ablation keys; with them, a sequential map
    over the swept values (per algorithm if several)."""
    from matplotlib import colormaps

    if not extra:
        cycle = colormaps["tab10"].colors
        return {g: _ALGO_COLORS.get(g[2], cycle[i % len(cycle)]) for i, g in enumerate(gkeys)}
    out = {}
    by_cell: dict[tuple, list[tuple]] = {}
    for g in gkeys:
        by_cell.setdefault(g[:3], []).append(g)
    maps = ["viridis", "plasma", "cividis", "magma"]
    algos = sorted({g[2] for g in gkeys}, key=lambda a: _order(a, _ALGO_ORDER))
    for cell, members in by_cell.items():
        cmap = colormaps[maps[algos.index(cell[2]) % len(maps)]]
        members = sorted(members, key=lambda r: _group_sort_key(r, extra))
        for i, g in enumerate(members):
            out[g] = cmap(0.85 * i / max(1, len(members) - 1))
    return out


def plot_ablation(
    df: pd.DataFrame,
    env: Any,
    buffer: Any,
    keys: Sequence[str],
    path: str | os.PathLike | None = None,
):
    """One env x buffer, one line (mean +- std over seeds) per value of the swept
    ``keys`` (and per algorithm where several were run); complete runs only."""
    from matplotlib.figure import Figure

    keys = list(keys)
    allkeys = [*CELL_KEYS, *keys]
    curves = [cv for cv in _group_curves(df, allkeys) if cv[0][0] == env and cv[0][1] == buffer]
    if not curves:
        raise ReportError(f"no complete run for {env} / {buffer}")
    with_algo = len({cv[0][2] for cv in curves}) > 1
    colors = _colors([cv[0] for cv in curves], keys)
    fig = Figure(figsize=(7.0, 4.6), layout="constrained")
    ax = fig.subplots()
    for gkey, x, mean, std, n in curves:
        col = colors[gkey]
        ax.plot(x, mean, color=col, lw=1.6, label=_line_label(gkey, keys, n, with_algo))
        ax.fill_between(x, mean - std, mean + std, color=col, alpha=0.15, lw=0)
    algos = "" if with_algo else f" / {algo_label(curves[0][0][2])}"
    _style_panel(ax, df, env, buffer, f"{algos}: {', '.join(keys)}")
    ax.legend(fontsize="small", loc="best")
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


def plot_performance_profile(
    df: pd.DataFrame,
    path: str | os.PathLike | None = None,
    group_by: Sequence[str] | None = None,
    best: Mapping[str, float] | None = None,
    reps: int = DEFAULT_REPS,
):
    """Performance profiles (Agarwal et al. 2021): per buffer (columns) and metric (rows:
    final, AUC) the fraction of runs, over all usable envs, whose normalized score
    (:func:`normalized_runs`) is above tau, one line per algo (x swept setting) with its 95%
    stratified bootstrap band (rliable's ``create_performance_profile``)."""
    from matplotlib.figure import Figure

    from torchrl_dqbs.train import stats

    runs = normalized_runs(df, group_by, best)
    extra = runs.attrs["group_by"]
    if runs.empty:
        raise ReportError("no complete run of an env with a normalization to profile")
    bufs = sorted(runs["buffer"].unique(), key=lambda b: _order(b, _BUFFER_ORDER))
    scores = runs[[f"{m}_norm" for m in METRICS]].to_numpy(float)
    lo = min(0.0, math.floor(np.nanmin(scores) * 20) / 20)
    hi = max(1.0, math.ceil(np.nanmax(scores) * 20) / 20)
    taus = np.linspace(lo, hi, 101)
    envs = sorted(runs["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
    fig = Figure(figsize=(5.2 * len(bufs), 3.8 * len(METRICS)), layout="constrained")
    axes = fig.subplots(len(METRICS), len(bufs), squeeze=False)
    pseudo = sorted(
        {(None, *_profile_key(g)) for g in runs["_gkey"]}, key=lambda r: _group_sort_key(r, extra)
    )
    colors = _colors(pseudo, extra)
    for c, buf in enumerate(bufs):
        here = runs[runs["buffer"] == buf]
        for r, metric in enumerate(METRICS):
            ax = axes[r][c]
            for g in pseudo:
                members = here[here["_gkey"].map(_profile_key) == g[1:]]
                if members.empty:
                    continue
                mine = sorted(members["env"].unique(), key=lambda e: _order(e, _ENV_ORDER))
                m, _n, _ = _score_matrix(members, f"{metric}_norm", mine)
                prof, ci = stats.performance_profile({"g": m}, taus, reps=reps)
                label = _line_label(g, extra, m.size)
                if mine != envs:
                    label += f" [{', '.join(env_label(e) for e in mine)}]"
                ax.plot(taus, prof["g"], color=colors[g], lw=1.6, label=label)
                if np.isfinite(ci["g"]).all():
                    ax.fill_between(taus, ci["g"][0], ci["g"][1], color=colors[g], alpha=0.15, lw=0)
            ax.set_title(f"{buf} replay: {'final' if metric == 'final' else 'AUC'}")
            ax.set_xlabel("normalized score tau (0 = random policy, 1 = best)")
            ax.set_ylabel("fraction of runs with score > tau")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize="small", loc="best")
    fig.suptitle(
        "performance profiles over "
        + ", ".join(env_label(e) for e in envs)
        + " (n = runs; band: 95% stratified bootstrap CI)"
    )
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


# --------------------------------------------------------------------------- output


def _fmt(x: Any, nd: int = 1) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}"


def _fmt_ci(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.1f}, {hi:.1f}]"


def _md_escape(s: Any) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def summary_markdown(
    summary: pd.DataFrame,
    df: pd.DataFrame,
    dirs: Sequence[str],
    vs: pd.DataFrame | None = None,
    cell_table: pd.DataFrame | None = None,
    poi_table: pd.DataFrame | None = None,
) -> str:
    """``summary.md``; ``vs``, ``cell_table`` and ``poi_table`` are :func:`versus`'s,
    :func:`cell_statistics`'s and :func:`improvement`'s tables (computed here when not
    given)."""
    extra = summary.attrs.get("group_by", [])
    runs = run_table(df)
    n_complete = int((runs["status"] == "complete").sum())
    lines = [
        "# DQBS report",
        "",
        (
            f"Sources: {', '.join(f'`{d}`' for d in dirs)}. "
            f"{len(runs)} run(s) found, {n_complete} complete, {len(runs) - n_complete} not."
        ),
        "Grouped by env x buffer x algo"
        + (f" x {' x '.join(f'`{k}`' for k in extra)}" if extra else "")
        + "; seeds are the replicates.",
        "",
        (
            "Final = `return_smoothed` at the last evaluation (episode = configured `episodes`); "
            "AUC = mean of `return_smoothed` over the evaluations (normalized area under the "
            "smoothed curve). Mean over complete seeds; CI = 95% percentile bootstrap of the mean "
            "(scipy, fixed seed; `-` with one seed, and crude with few). "
            "Paper = its Figure 2 at the last episode, read by eye off its plots at its own "
            "settings (approximate: +-5 CartPole, +-15 elsewhere; `-` unless the runs trained "
            "the paper's 200 episodes, 400 on MountainCar, and `-` in a cell that an ablation "
            "splits: Figure 2 is not the paper's ablation figures)."
        ),
        "",
    ]
    head = [
        "env",
        "buffer",
        "algo",
        *extra,
        "n seeds",
        "final mean",
        "final 95% CI",
        "AUC mean",
        "AUC 95% CI",
        "paper final (approx.)",
    ]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for _, r in summary.iterrows():
        n = f"{r['n_seeds']}" + (
            f" (+{r['n_not_complete']} not complete)" if r["n_not_complete"] else ""
        )
        paper = "-" if not np.isfinite(r["paper_final"]) else f"~{r['paper_final']:.0f}"
        cells = [
            env_label(r["env"]),
            r["buffer"],
            algo_label(r["algo"]),
            *(_fmt_value(r[k]) for k in extra),
            n,
            _fmt(r["final_mean"]),
            _fmt_ci(r["final_ci_low"], r["final_ci_high"]),
            _fmt(r["auc_mean"]),
            _fmt_ci(r["auc_ci_low"], r["auc_ci_high"]),
            paper,
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    if vs is None:
        vs = _versus_table(df)
    if not vs.empty:
        lines += [
            "",
            "## DQBS against DQN and the ablations",
            "",
            (
                "Difference of the means (DQBS - baseline) with its 95% percentile-bootstrap CI "
                "(each algorithm's seeds resampled independently; crude with 4 seeds), the "
                "probability of improvement P(DQBS seed > baseline seed) over all seed pairs "
                "(Mann-Whitney U / (n x m); 1 = every DQBS seed above every baseline seed, "
                "0.5 = no difference) and the verdict: better / worse where the CI of the "
                "difference excludes 0, else not separated."
            ),
            "",
            "| env | buffer | metric | baseline | DQBS | baseline's | DQBS - baseline | 95% CI "
            "| P(improvement) | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for _, r in vs.iterrows():
            cells = [
                env_label(r["env"]),
                r["buffer"],
                r["metric"].replace("auc", "AUC"),
                algo_label(r["baseline"]),
                *_difference_cells(r),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    paper = _paper_buffer_table(df)
    if not paper.empty:
        lines += [
            "",
            "## The paper code's prioritized replay against standard PER",
            "",
            (
                "Each algorithm with `buffer=paper_prioritized` (a reproduction of the paper "
                "code's prioritized replay) against itself with `buffer=prioritized` (standard "
                "PER): difference of the means (paper's - standard) with its 95% CI, P(a seed "
                "with the paper's buffer > a seed with standard PER) and the verdict, as above."
            ),
            "",
            "| env | algo | metric | paper's buffer | standard PER | paper's - standard | "
            "95% CI | P(improvement) | verdict |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for _, r in paper.iterrows():
            cells = [
                env_label(r["env"]),
                algo_label(r["buffer"]),  # the column holds the algorithm (between="buffer")
                r["metric"].replace("auc", "AUC"),
                *_difference_cells(r),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    if cell_table is None:
        cell_table = cell_statistics(df, extra)
    if poi_table is None:
        poi_table = improvement(df, extra)
    lines += _cells_markdown(cell_table, extra) + _improvement_markdown(poi_table, extra)
    lines += ["", "## Incomplete / failed runs (excluded from the statistics and figures)", ""]
    bad = incomplete_runs(df)
    if bad.empty:
        lines.append("None.")
    else:
        lines.append("| run dir | status | env | buffer | algo | seed | reason |")
        lines.append("|---|---|---|---|---|---|---|")
        for _, r in bad.iterrows():
            cells = [
                f"`{r['run_dir']}`",
                r["status"],
                _fmt_value(r["env"]),
                _fmt_value(r["buffer"]),
                _fmt_value(r["algo"]),
                _fmt_value(r["seed"]),
                r["reason"],
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in cells) + " |")
    warn = runs[(runs["status"] == "complete") & (runs["reason"] != "")]
    if not warn.empty:
        lines += ["", "## Notes on complete runs", ""]
        lines += [f"- `{r['run_dir']}`: {_md_escape(r['reason'])}" for _, r in warn.iterrows()]
    return "\n".join(lines) + "\n"


def _difference_cells(r: Any) -> list[str]:
    """A :func:`versus` row's cells from the two means on: means (n), difference, CI, P, verdict."""
    return [
        f"{_fmt(r['algo_mean'])} (n={r['n_algo']})",
        f"{_fmt(r['baseline_mean'])} (n={r['n_baseline']})",
        f"{r['difference']:+.1f}",
        _fmt_ci(r["ci_low"], r["ci_high"]),
        f"{r['p_improvement']:.2f}",
        r["verdict"],
    ]


def _ci(r: Any, name: str) -> str:
    return _fmt_ci(r[f"{name}_ci_low"], r[f"{name}_ci_high"])


def _cells_markdown(cells: pd.DataFrame, extra: Sequence[str]) -> list[str]:
    if cells.empty:
        return []
    lines = [
        "",
        "## Mean and IQM per cell",
        "",
        (
            "Over the complete seeds of each cell, with 95% percentile bootstrap CIs over seeds "
            "(rliable's stratified bootstrap with one task, i.e. the plain bootstrap; "
            f"{_reps_note(cells)}; `-` with one seed). IQM = interquartile mean, "
            "`scipy.stats.trim_mean(x, 0.25)`: with 4 seeds the mean of the middle 2. "
            "The mean's CI here is rliable's (other resamples than the first table's scipy "
            "CI, so its ends can differ slightly)."
        ),
        "",
    ]
    head = [
        "env",
        "buffer",
        "algo",
        *extra,
        "n seeds",
        "final mean",
        "95% CI",
        "final IQM",
        "95% CI",
        "AUC mean",
        "95% CI",
        "AUC IQM",
        "95% CI",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    keys = [*CELL_KEYS, *extra]
    for _, part in cells.groupby(keys, sort=False, dropna=False):
        f = part[part["metric"] == "final"].iloc[0]
        a = part[part["metric"] == "auc"].iloc[0]
        row = [
            env_label(f["env"]),
            f["buffer"],
            algo_label(f["algo"]),
            *(_fmt_value(f[k]) for k in extra),
            str(f["n_seeds"]),
            _fmt(f["mean"]),
            _ci(f, "mean"),
            _fmt(f["iqm"]),
            _ci(f, "iqm"),
            _fmt(a["mean"]),
            _ci(a, "mean"),
            _fmt(a["iqm"]),
            _ci(a, "iqm"),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    return lines


def _reps_note(frame: pd.DataFrame) -> str:
    reps = frame.attrs.get("reps")
    return f"{reps} resamples, seeded" if reps else "seeded"


def _pair_label(algo: Any, setting: str) -> str:
    return algo_label(algo) + (f" {setting}" if setting else "")


def _fmt_p_ci(lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.2f}, {hi:.2f}]"


def _improvement_markdown(poi: pd.DataFrame, extra: Sequence[str]) -> list[str]:
    if poi.empty:
        return []
    lines = [
        "",
        "## Probability of improvement",
        "",
        (
            "P(X > Y) = P(a seed of X ends above a seed of Y) + 0.5 P(tie), counted over all "
            "seed pairs of the cell (Agarwal et al. 2021; 1 = every X seed above every Y seed, "
            "0.5 = no difference), with its 95% percentile bootstrap CI (each side's seeds "
            f"resampled independently, rliable; {_reps_note(poi)}; `-` unless both have 2 seeds; "
            "with 4 seeds a side the CI is wide)."
        ),
        "",
        "| env | buffer | X | Y | P(X > Y) final | 95% CI | P(X > Y) AUC | 95% CI |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, part in poi.groupby(
        ["env", "buffer", "algo", "algo_setting", "baseline", "baseline_setting"],
        sort=False,
        dropna=False,
    ):
        f = part[part["metric"] == "final"].iloc[0]
        a = part[part["metric"] == "auc"].iloc[0]
        row = [
            env_label(f["env"]),
            f["buffer"],
            f"{_pair_label(f['algo'], f['algo_setting'])} (n={f['n_algo']})",
            f"{_pair_label(f['baseline'], f['baseline_setting'])} (n={f['n_baseline']})",
            f"{f['p_improvement']:.2f}",
            _fmt_p_ci(f["ci_low"], f["ci_high"]),
            f"{a['p_improvement']:.2f}",
            _fmt_p_ci(a["ci_low"], a["ci_high"]),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    return lines


def aggregate_markdown(
    agg: pd.DataFrame, agg_poi: pd.DataFrame, norm: pd.DataFrame, dirs: Sequence[str]
) -> str:
    """``aggregate.md``: the normalization constants, the across-env aggregates
    (:func:`aggregate`) and the average probability of improvement
    (:func:`aggregate_improvement`)."""
    from torchrl_dqbs.train import stats

    extra = agg.attrs.get("group_by", [])
    lines = [
        "# DQBS report: aggregates across envs",
        "",
        (
            f"Sources: {', '.join(f'`{d}`' for d in dirs)}. Statistics of Agarwal et al., "
            '"Deep Reinforcement Learning at the Edge of the Statistical Precipice" (NeurIPS '
            "2021), computed with rliable."
        ),
        "",
        "## Normalization",
        "",
        (
            "Each run's final and AUC return (as in `summary.md`) is scaled to "
            "(return - random) / (best - random): 0 = a uniformly random policy, 1 = the best "
            "reachable return. The random policy's return is MEASURED with the trainer's "
            "evaluation protocol (`python scripts/random_policy_returns.py --episodes 25`: "
            "25 episodes x the seeds 227, 222, 1003, 1123, seeded as the trainer's evaluation "
            "episodes, returns discounted by 0.999; `torchrl_dqbs.train.stats.RANDOM_POLICY_RETURN`, "
            "mean and its 95% bootstrap CI). The best return is exact for CartPole-v0 "
            f"((1 - 0.999^200) / (1 - 0.999) = {stats.CARTPOLE_BEST:.2f}); for Acrobot-v1 and "
            "MountainCar-v0 it is not known exactly, and is the best final return observed over "
            "all complete runs of that env in these data (unless given with `--best ENV=VALUE`): "
            "the normalized scores there are relative to the best run in this report, so they "
            "change with the data it reads, and that run scores exactly 1."
        ),
        "",
        "| env | random policy return (95% CI, episodes) | best return | source of the best |",
        "|---|---|---|---|",
    ]
    for _, r in norm.iterrows():
        rnd = (
            "not measured"
            if not np.isfinite(r["random"])
            else f"{r['random']:.2f} [{r['random_ci_low']:.2f}, {r['random_ci_high']:.2f}], "
            f"n={r['random_episodes']}"
        )
        src = r["best_source"] + ("" if r["usable"] else "; NOT USABLE, env left out")
        lines.append(
            "| "
            + " | ".join(_md_escape(c) for c in [env_label(r["env"]), rnd, f"{r['best']:.2f}", src])
            + " |"
        )
    lines += [
        "",
        "## Aggregate normalized scores",
        "",
        (
            "Over all runs of all envs a group ran: mean, IQM (25% trimmed mean over runs x envs) "
            "and optimality gap (mean of max(0, 1 - score)), each with its 95% percentile "
            "stratified bootstrap CI (seeds resampled within each env; "
            f"{_reps_note(agg)}). Runs per env: where envs have different seed counts, each "
            "keeps its first n seeds (sorted). Groups that ran different envs are not "
            "comparable."
        ),
        "",
    ]
    head = [
        "buffer",
        "algo",
        *extra,
        "metric",
        "envs",
        "runs per env",
        "mean",
        "95% CI",
        "IQM",
        "95% CI",
        "optimality gap",
        "95% CI",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for _, r in agg.iterrows():
        nr = (
            str(r["n_runs"])
            if len(set(str(r["n_runs_available"]).split())) == 1
            else (f"{r['n_runs']} (of {r['n_runs_available']})")
        )
        row = [
            r["buffer"],
            algo_label(r["algo"]),
            *(_fmt_value(r[k]) for k in extra),
            "final" if r["metric"] == "final" else "AUC",
            ", ".join(env_label(e) for e in str(r["envs"]).split()),
            nr,
            _fmt(r["mean"], 3),
            _fmt_p_ci3(r, "mean"),
            _fmt(r["iqm"], 3),
            _fmt_p_ci3(r, "iqm"),
            _fmt(r["optimality_gap"], 3),
            _fmt_p_ci3(r, "optimality_gap"),
        ]
        lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    if not agg_poi.empty:
        lines += [
            "",
            "## Average probability of improvement across envs",
            "",
            (
                "P(X > Y) per env (seed pairs, ties half), averaged over the envs both ran, "
                "with its 95% stratified independent bootstrap CI (rliable; "
                f"{_reps_note(agg_poi)})."
            ),
            "",
            "| buffer | X | Y | envs | P(X > Y) final | 95% CI | P(X > Y) AUC | 95% CI |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for _, part in agg_poi.groupby(
            ["buffer", "algo", "algo_setting", "baseline", "baseline_setting"],
            sort=False,
            dropna=False,
        ):
            f = part[part["metric"] == "final"].iloc[0]
            a = part[part["metric"] == "auc"].iloc[0]
            row = [
                f["buffer"],
                f"{_pair_label(f['algo'], f['algo_setting'])} (n={f['n_algo']})",
                f"{_pair_label(f['baseline'], f['baseline_setting'])} (n={f['n_baseline']})",
                ", ".join(env_label(e) for e in str(f["envs"]).split()),
                f"{f['p_improvement']:.2f}",
                _fmt_p_ci(f["ci_low"], f["ci_high"]),
                f"{a['p_improvement']:.2f}",
                _fmt_p_ci(a["ci_low"], a["ci_high"]),
            ]
            lines.append("| " + " | ".join(_md_escape(c) for c in row) + " |")
    lines += [
        "",
        (
            "Figure: `performance_profile.png`, the fraction of runs whose normalized "
            "score exceeds tau, per buffer and metric, with 95% stratified bootstrap bands."
        ),
    ]
    return "\n".join(lines) + "\n"


def _fmt_p_ci3(r: Any, name: str) -> str:
    lo, hi = r[f"{name}_ci_low"], r[f"{name}_ci_high"]
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "-"
    return f"[{lo:.3f}, {hi:.3f}]"


def _csv_ready(frame: pd.DataFrame) -> pd.DataFrame:
    out = frame.copy()
    stat = [
        c
        for c in out.columns
        if c in ("final", "auc", "paper_final") or c.startswith(("final_", "auc_"))
    ]
    out[stat] = out[stat].astype(float).round(2)
    return out


def write_report(
    dirs: Sequence[str | os.PathLike],
    out: str | os.PathLike | None = None,
    group_by: Sequence[str] | None = None,
    reps: int = DEFAULT_REPS,
    best: Mapping[str, float] | None = None,
) -> dict[str, Path]:
    """Load, summarize, plot and write everything; returns the written paths by name.
    ``reps``: bootstrap resamples of the rliable statistics; ``best``: env -> best reachable
    return, replacing the default (:func:`normalization`)."""
    dirs = [str(d) for d in dirs]
    _require_rliable()
    df = load_runs(dirs, keys=[k for k in (group_by or []) if k not in CELL_KEYS])
    summary = summarize(df, group_by)
    extra = summary.attrs["group_by"]
    out = Path(out) if out is not None else Path(dirs[0]) / "report"
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    written["summary.csv"] = out / "summary.csv"
    _csv_ready(summary).to_csv(written["summary.csv"], index=False)
    written["runs.csv"] = out / "runs.csv"
    _csv_ready(run_table(df)).to_csv(written["runs.csv"], index=False)
    vs, paper = _versus_table(df), _paper_buffer_table(df)
    for name, frame in (("versus.csv", vs), ("paper_buffer.csv", paper)):
        if not frame.empty:
            written[name] = out / name
            _versus_csv(frame).to_csv(written[name], index=False)
    cells = cell_statistics(df, extra, reps=reps)
    poi = improvement(df, extra, reps=reps)
    for frame in (cells, poi):
        frame.attrs["reps"] = reps
    written["cell_stats.csv"] = out / "cell_stats.csv"
    _round(cells).to_csv(written["cell_stats.csv"], index=False)
    if not poi.empty:
        written["improvement.csv"] = out / "improvement.csv"
        _round(poi).to_csv(written["improvement.csv"], index=False)
    written["summary.md"] = out / "summary.md"
    written["summary.md"].write_text(summary_markdown(summary, df, dirs, vs, cells, poi))

    norm = normalization(df, best)
    if norm["usable"].any():
        agg = aggregate(df, extra, best, reps=reps)
        agg_poi = aggregate_improvement(df, extra, reps=reps, best=best)
        for frame in (agg, agg_poi):
            frame.attrs["reps"] = reps
        written["normalization.csv"] = out / "normalization.csv"
        _round(norm, 3).to_csv(written["normalization.csv"], index=False)
        written["aggregate.csv"] = out / "aggregate.csv"
        _round(agg, 4).to_csv(written["aggregate.csv"], index=False)
        if not agg_poi.empty:
            written["aggregate_improvement.csv"] = out / "aggregate_improvement.csv"
            _round(agg_poi).to_csv(written["aggregate_improvement.csv"], index=False)
        written["aggregate.md"] = out / "aggregate.md"
        written["aggregate.md"].write_text(aggregate_markdown(agg, agg_poi, norm, dirs))
        written["performance_profile.png"] = out / "performance_profile.png"
        plot_performance_profile(df, written["performance_profile.png"], extra, best, reps)

    envs, bufs = _cells(df)
    if envs:
        written["comparison.png"] = out / "comparison.png"
        plot_comparison(df, written["comparison.png"], group_by=extra)
        if extra:
            complete = df[df["status"] == "complete"]
            for env in envs:
                for buf in bufs:
                    if not ((complete["env"] == env) & (complete["buffer"] == buf)).any():
                        continue
                    name = f"ablation_{_slug(env)}_{_slug(buf)}.png"
                    written[name] = out / name
                    plot_ablation(df, env, buf, extra, written[name])
    return written


def _round(frame: pd.DataFrame, nd: int = 4) -> pd.DataFrame:
    out = frame.copy()
    floats = [
        c
        for c in out.columns
        if pd.api.types.is_float_dtype(out[c]) and c not in ("buffer.alpha", "buffer.beta", "lr")
    ]
    out[floats] = out[floats].round(nd)
    return out


def _parse_best(items: Sequence[str] | None) -> dict[str, float]:
    out = {}
    for item in items or []:
        env, sep, value = item.partition("=")
        try:
            out[env.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not env.strip():
            raise ReportError(f"--best takes ENV=VALUE (e.g. acrobot=-60), not {item!r}")
    return out


def _slug(v: Any) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(v))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchrl_dqbs.train.report",
        description="Figures (paper's Figure 2 form, ablations) and a summary table "
        "(final and AUC returns with 95%% bootstrap CIs) from trainer run "
        "directories / Hydra multirun sweeps.",
    )
    p.add_argument(
        "dirs",
        nargs="+",
        metavar="sweep_dir",
        help="run or sweep directories, searched recursively for .hydra/config.yaml",
    )
    p.add_argument(
        "--out", default=None, help="output directory (default: <first sweep_dir>/report)"
    )
    p.add_argument(
        "--group-by",
        nargs="*",
        default=None,
        metavar="KEY",
        help="dotted config keys to group by besides env, buffer, algo, "
        "replacing the detected swept keys (none given: those three only)",
    )
    p.add_argument(
        "--reps",
        type=int,
        default=DEFAULT_REPS,
        help="bootstrap resamples of the rliable statistics (mean / IQM CIs, "
        f"probability of improvement, aggregates, profiles; default {DEFAULT_REPS})",
    )
    p.add_argument(
        "--best",
        nargs="*",
        default=None,
        metavar="ENV=VALUE",
        help="best reachable return of an env for the normalized scores (e.g. a "
        "literature value), replacing the default: exact for cartpole, the "
        "best final return in the data for acrobot and mountaincar",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0 ok, 2 bad input)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed its message already
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        if args.reps < 1:
            raise ReportError(f"--reps must be >= 1, not {args.reps}")
        written = write_report(
            args.dirs, args.out, args.group_by, reps=args.reps, best=_parse_best(args.best)
        )
    except ReportError as e:
        print(f"report: error: {e}", file=sys.stderr)
        return 2
    out_dir = written["summary.md"].parent
    print(f"report: wrote {', '.join(written)} to {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

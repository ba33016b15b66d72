"""Run directories -> rows: discovery, loading, the run table, and how runs group into cells.

A run's cell is env x buffer x algo, plus the ablation keys a sweep varied
(:func:`swept_keys`); the sort orders and labels here are the ones every table and
figure uses."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from torchrl_dqbs.train.report import catalog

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


#: The order of the tables and figures: the paper's Figure 2 (its envs, buffers and
#: algorithms), then anything else by name.
_ENV_ORDER = ["cartpole", "acrobot", "mountaincar"]


_BUFFER_ORDER = ["random", "prioritized", "paper_prioritized"]


_ALGO_ORDER = ["dqn", "backward_dqn", "multibatch_dqn", "dqbs"]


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


class ReportError(Exception):
    """Bad input for the report (reported as one line, exit code 2)."""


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


def incomplete_runs(df: pd.DataFrame) -> pd.DataFrame:
    """The runs that are not complete: run_dir, status, reason and their keys."""
    runs = run_table(df)
    cols = ["run_dir", "status", "reason", "env", "buffer", "algo", "seed", "n_evals"]
    return runs.loc[runs["status"] != "complete", cols].reset_index(drop=True)


def env_label(env: Any) -> str:
    """An env's gymnasium id (``conf/env/<env>.yaml``), else its name as given."""
    known = catalog.envs().get(env)
    return known.id if known else str(env)


def algo_label(algo: Any) -> str:
    """An algorithm's ``label`` (``conf/algo/<algo>.yaml``), else its name as given."""
    known = catalog.algos().get(algo)
    return known.label if known else str(algo)


def _fmt_value(v: Any) -> str:
    v = _hashable(v)
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)
